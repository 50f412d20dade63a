"""The fork server make's recipes run through: a command forked from it behaves as the same
command run as its own process (output, status, signals, environment), and it never serves
stale code, a second copy, or from a process with threads."""

from __future__ import annotations

import json
import os
import resource
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from rgdagger.experiment import forkserver
from rgdagger.experiment.forkserver import ProtocolError, Request
from rgdagger.heap import keep_freed_memory
from rgdagger.train.synthetic import make_synthetic_set

ROOT = Path(__file__).resolve().parents[1]
PROBE = """
import os, sys, time
print("out", sys.argv[1:], os.getcwd(), os.environ.get("PROBE_VALUE"), oct(os.umask(0)))
print("err line", file=sys.stderr)
if sys.argv[1] == "sleep":
    open(sys.argv[2], "w").write(str(os.getpid()))
    time.sleep(60)
raise SystemExit(int(sys.argv[1]))
"""


def wait_for(check, seconds: float = 20.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(0.05)
    return False


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A running server (full preload: torch and the rest) and a folder with a probe module."""
    root = tmp_path_factory.mktemp("fs")
    (root / "probe_mod.py").write_text(PROBE)
    folder = root / "srv"
    proc = subprocess.Popen([sys.executable, "-m", "rgdagger.experiment.forkserver", str(folder)],
                            env={**os.environ, "PYTHONPATH": str(root)}, cwd=root)  # fmt: skip
    assert wait_for(lambda: (folder / forkserver.SOCKET).exists(), 60), "server never bound"
    yield root, folder, proc
    proc.terminate()
    proc.wait(10)


def timed(
    root: Path, folder: Path, *args: str, module: str = "probe_mod", **kw
) -> subprocess.Popen:
    """The recipe's client, as make runs it (the server's environment and import path)."""
    cmd = [sys.executable, "-m", "rgdagger.experiment.timed", "--timings", str(root / "t.csv"),
           "--kind", "probe", "--output", "o", "--server", str(folder), "--", "-m", module,
           *args]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(root), "PROBE_VALUE": "v42"}
    return subprocess.Popen(cmd, env=env, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)  # fmt: skip


def forked(folder: Path) -> int:
    return (folder / forkserver.LOG).read_text().count(" forked ")


def test_a_request_round_trips_and_bad_ones_are_refused():
    req = Request("k", ("-m", "rgdagger.train", "--x"), "/tmp", {"A": "1"}, 0o027)
    assert Request.decode(req.encode()[4:]) == req
    assert req.module == "rgdagger.train"
    assert Request("k", ("-c", "pass"), "/").module is None
    for bad in (b"not json", b"{}", b'{"key": 1, "argv": 3, "cwd": "/", "env": [], "umask": 0}'):
        with pytest.raises(ProtocolError):
            Request.decode(bad)
    with pytest.raises(ProtocolError, match="over"):
        Request("k", ("-m", "x"), "/", {"BIG": "x" * forkserver.MAX_REQUEST}).encode()


def test_a_command_runs_forked_with_the_clients_stdio_cwd_env_and_status(server):
    root, folder, _ = server
    before = forked(folder)
    proc = timed(root, folder, "3")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 3
    assert out == f"out ['3'] {root} v42 0o22\n"
    assert err == "err line\n"
    assert forked(folder) == before + 1, "it ran in the server, not as a process of its own"
    assert not (root / "t.csv").exists(), "a failed command records no time"
    ok = timed(root, folder, "0")
    assert ok.communicate(timeout=60)[0].startswith("out ['0']") and ok.returncode == 0
    assert "probe" in (root / "t.csv").read_text()


def test_a_signal_to_the_client_reaches_the_command(server):
    root, folder, _ = server
    pid_file = root / "sleeper.pid"
    proc = timed(root, folder, "sleep", str(pid_file))
    assert wait_for(lambda: pid_file.exists() and pid_file.read_text())
    child = int(pid_file.read_text())
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=20)
    assert proc.returncode == 128 + signal.SIGTERM  # as the shell reports a killed command
    assert wait_for(lambda: not Path(f"/proc/{child}").exists())


def test_a_killed_client_takes_its_command_with_it(server):
    root, folder, _ = server
    pid_file = root / "orphan.pid"
    pid_file.unlink(missing_ok=True)
    proc = timed(root, folder, "sleep", str(pid_file))
    assert wait_for(lambda: pid_file.exists() and pid_file.read_text())
    child = int(pid_file.read_text())
    proc.kill()  # SIGKILL: no chance to forward anything
    proc.communicate(timeout=20)
    assert wait_for(lambda: not Path(f"/proc/{child}").exists()), "the command outlived make"


def test_a_second_server_for_the_folder_exits_at_once(server):
    _, folder, proc = server
    t0 = time.monotonic()
    assert forkserver.serve(folder, preload=()) is None
    assert time.monotonic() - t0 < 5 and proc.poll() is None
    assert forkserver.server_running(folder)


def test_a_client_of_other_code_is_refused_and_the_server_steps_aside(tmp_path, monkeypatch):
    folder = tmp_path / "srv"
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from pathlib import Path; "
                             "from rgdagger.experiment.forkserver import serve; "
                             f"serve(Path({str(folder)!r}), preload=())"])  # fmt: skip
    assert wait_for(lambda: (folder / forkserver.SOCKET).exists())
    monkeypatch.setattr(forkserver, "server_key", lambda env=None: "edited since")
    assert forkserver.run(folder, ["-m", "json.tool", "--help"]) is None  # the caller runs it
    assert proc.wait(10) == 0, "a stale server exits once its commands are done"
    assert not (folder / forkserver.SOCKET).exists()
    assert "refused: stale" in (folder / forkserver.LOG).read_text()


def test_no_server_means_the_caller_runs_it_and_one_is_started(tmp_path):
    folder = tmp_path / "srv"
    assert forkserver.run(folder, ["-m", "json.tool", "--help"]) is None
    assert wait_for(lambda: (folder / forkserver.SOCKET).exists(), 60), "no server started"
    assert forkserver.run(folder, ["-c", "print(1)"]) is None, "only -m commands are forked"
    (folder / forkserver.LOCK).unlink()  # the run's folder removed: the server goes too
    assert wait_for(lambda: not forkserver.server_running(folder) and
                    not (folder / forkserver.SOCKET).exists(), 10)  # fmt: skip


def test_a_folder_deeper_than_a_socket_path_may_be_is_served(tmp_path):
    folder = tmp_path / ("d" * 60) / ("e" * 60) / "srv"
    assert len(str(folder / forkserver.SOCKET)) > 107  # AF_UNIX's limit
    code = f"from pathlib import Path; from rgdagger.experiment.forkserver import serve; " \
           f"serve(Path({str(folder)!r}), preload=(), idle_s=60)"  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        assert wait_for(lambda: (folder / forkserver.SOCKET).exists())
        client = f"from pathlib import Path; from rgdagger.experiment.forkserver import run; " \
                 f"print(run(Path({str(folder)!r}), ['-m', 'json.tool', '--help']))"  # fmt: skip
        out = subprocess.run([sys.executable, "-c", client], capture_output=True, text=True,
                             check=True)  # fmt: skip
        assert out.stdout.splitlines()[-1] == "0"
        assert " forked " in (folder / forkserver.LOG).read_text()
    finally:
        proc.terminate()
        proc.wait(10)


def test_an_idle_server_exits(tmp_path):
    code = f"from pathlib import Path; from rgdagger.experiment.forkserver import serve; " \
           f"serve(Path({str(tmp_path)!r}), preload=(), idle_s=0.5)"  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", code])
    assert proc.wait(15) == 0
    assert "exiting: idle" in (tmp_path / forkserver.LOG).read_text()


def test_a_server_whose_imports_started_threads_does_not_serve(tmp_path):
    (tmp_path / "threaded_mod.py").write_text(
        "import threading, time\n"
        "threading.Thread(target=time.sleep, args=(30,), daemon=True).start()\n"
    )
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(tmp_path)!r})
        from pathlib import Path; from rgdagger.experiment.forkserver import serve
        assert serve(Path({str(tmp_path / "srv")!r}), preload=("threaded_mod",)) is None
    """)
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    assert not (tmp_path / "srv" / forkserver.SOCKET).exists()
    assert "not serving: 2 threads" in (tmp_path / "srv" / forkserver.LOG).read_text()


def test_a_stranger_on_the_socket_is_refused_and_the_server_keeps_serving(server):
    root, folder, proc = server
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    conn.connect(str(folder / forkserver.SOCKET))
    conn.sendall(b"\xff\xff\xff\xffgarbage")  # no descriptors, a length over the limit
    reply = json.loads(conn.makefile().readline())
    conn.close()
    assert "error" in reply and proc.poll() is None
    ok = timed(root, folder, "0")
    assert ok.communicate(timeout=60)[0].startswith("out ['0']")


def test_the_same_training_forked_or_not_gives_the_same_weights(server, tmp_path):
    """The real thing: a small training through the server and as its own process."""
    root, folder, _ = server
    data = make_synthetic_set(tmp_path / "data", n=96, tracks=4, members=2, seed=5)
    args = ["--data", str(data), "--seed", "3", "--set", "train.epochs=2", "--members", "2"]
    before = forked(folder)
    proc = timed(root, folder, *args, "--out", str(tmp_path / "forked.safetensors"),
                 module="rgdagger.train")  # fmt: skip
    assert proc.communicate(timeout=300) and proc.returncode == 0
    assert forked(folder) == before + 1
    alone = [
        sys.executable,
        "-m",
        "rgdagger.train",
        *args,
        "--out",
        str(tmp_path / "alone.safetensors"),
    ]
    subprocess.run(alone, check=True, cwd=ROOT, capture_output=True)
    cards = [json.loads((tmp_path / f"{m}.json").read_text()) for m in ("forked", "alone")]
    assert cards[0]["weights_sha256"] == cards[1]["weights_sha256"]
    assert cards[0]["metrics"]["threads"] == cards[1]["metrics"]["threads"]


def test_freed_memory_is_kept_so_a_reallocation_does_not_fault_again():
    assert keep_freed_memory()

    def faults_of_one_round() -> int:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        a = np.ones(3 << 20)  # 24 MB: above glibc's default mmap threshold, below the new one
        del a
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    faults_of_one_round()
    assert faults_of_one_round() < 1000  # the default: 6,000 faults (24 MB of 4 kB pages) a round


def test_a_client_with_another_hash_seed_is_not_served(tmp_path):
    """The hash seed is fixed when an interpreter starts (make exports PYTHONHASHSEED): a
    server started under another one would run the command under the wrong seed."""
    folder = tmp_path / "srv"
    serve = f"from pathlib import Path; from rgdagger.experiment.forkserver import serve; " \
            f"serve(Path({str(folder)!r}), preload=())"  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-c", serve], env={**os.environ, "PYTHONHASHSEED": "7"}
    )
    assert wait_for(lambda: (folder / forkserver.SOCKET).exists())
    client = f"from pathlib import Path; from rgdagger.experiment.forkserver import run; " \
             f"print(run(Path({str(folder)!r}), ['-m', 'json.tool', '--help']))"  # fmt: skip
    for seed, answer in (("7", "0"), ("8", "None")):
        out = subprocess.run([sys.executable, "-c", client], capture_output=True, text=True,
                             env={**os.environ, "PYTHONHASHSEED": seed}, check=True)  # fmt: skip
        assert out.stdout.splitlines()[-1] == answer, (seed, out.stdout)
    assert proc.wait(10) == 0 and "refused: stale" in (folder / forkserver.LOG).read_text()


def test_a_folder_others_may_enter_is_never_used(tmp_path):
    """A server folder others can write to could hold their socket: the client sends its
    environment to none (the caller runs the command itself) and starts no server there."""
    folder = tmp_path / "shared"
    folder.mkdir(mode=0o755)
    folder.chmod(0o755)
    assert forkserver.run(folder, ["-m", "json.tool", "--help"]) is None
    time.sleep(0.5)
    assert not (folder / forkserver.LOCK).exists() and not forkserver.server_running(folder)


def test_ray_hosts_keep_their_servers_on_their_own_disk(tmp_path):
    a, b = forkserver.local_folder(tmp_path / "runs/x"), forkserver.local_folder("/elsewhere/x")
    assert a != b and a.parent == b.parent
    assert a.parent.name == f"rgdagger-forkserver-{os.getuid()}"
    assert forkserver.local_folder(tmp_path / "runs/x/../x") == a  # the path, resolved


def test_exit_codes_read_as_the_shell_reports_them():
    assert [forkserver.shell_status(c) for c in (0, 3, -9, -15)] == [0, 3, 137, 143]
