"""The plan, its make rules and the scheduling arithmetic, without running anything."""

from __future__ import annotations

import csv
import re
import shlex
import sys

import pytest

from rgdagger.config import load_config
from rgdagger.experiment import timed
from rgdagger.experiment.__main__ import Measured, main, seed_stand_ins
from rgdagger.experiment.makefile import recipe, render_makefile, thread_env
from rgdagger.experiment.plan import Node, Plan, plan
from rgdagger.experiment.ray_executor import RayRun
from rgdagger.experiment.schedule import (
    Costs,
    Tally,
    bottom_levels,
    critical_path,
    list_schedule,
    needed,
    stale,
    time_left,
)
from rgdagger.experiment.timings import Timing, write_timings


def quick_plan(*overrides: str) -> Plan:
    cfg = load_config("configs/quick.toml", ["experiment.seeds=[0, 1]", *overrides])
    return plan(cfg, "configs/quick.toml")


def parse_makefile(text: str) -> dict[str, tuple[list[str], list[str]]]:
    """target -> (prerequisites, the recipe's command words after the interpreter)."""
    rules: dict[str, tuple[list[str], list[str]]] = {}
    lines = text.splitlines()
    for i, line in enumerate(lines):
        m = re.match(r"^(\S+): ?(.*)$", line)
        if not m or line.startswith((".PHONY", "RUN_DIR")) or i + 2 >= len(lines):
            continue
        if not lines[i + 2].startswith("\t"):
            continue  # an alias: no recipe
        words = shlex.split(lines[i + 2].strip().replace("$$", "$"))
        words = words[words.index("$(PY)") + 1 :]
        timed = ["-m", "rgdagger.experiment.timed", "--timings"]
        assert words[:3] == timed, "every recipe runs through the timing wrapper"
        assert words[words.index("--output") + 1] == m.group(1)
        rules[m.group(1)] = (m.group(2).split(), words[words.index("--") + 1 :])
    return rules


def test_the_makefile_has_exactly_the_plans_nodes_edges_and_commands():
    p = quick_plan()
    rules = parse_makefile(render_makefile(p))
    assert set(rules) == {n.output for n in p.nodes}
    for n in p.nodes:
        deps, args = rules[n.output]
        assert deps == list(n.inputs), n.output
        assert args == list(n.args), n.output
        assert "$@" not in " ".join(n.args) and "$^" not in " ".join(n.args)
    aliases = dict(re.findall(r"^(iter-\S+|experiment|report|replay|drives): (.*)$",
                              render_makefile(p), re.M))  # fmt: skip
    assert {k: tuple(v.split()) for k, v in aliases.items()} == p.aliases


def test_a_dollar_or_a_space_in_a_path_survives_make_and_the_shell():
    node = Node("drive", "runs/a b/$x.mcap", (), ("-m", "m", "--out", "runs/a b/$x.mcap"), "r")
    text = render_makefile(Plan("runs", (node,), {}))
    assert "'runs/a b/$$x.mcap'" in text  # make turns $$ into $, the shell keeps the quotes


def test_threads_are_pinned_for_every_node_by_the_plan():
    p = quick_plan("experiment.member_tasks=true")
    kinds = {n.kind: n.threads for n in p.nodes}
    assert kinds == {"drive": 1, "test": 1, "data": 1, "train": 1, "merge": 1, "report": 1,
                     "replay": 1}  # fmt: skip
    assert "OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PY) -m rgdagger.experiment.timed" in (
        render_makefile(p)
    )
    # train.threads = 0 (one per core): the training is left to torch's default, unpinned,
    # and a scheduler still reserves one CPU for it
    cfg = load_config("configs/quick.toml", ["train.threads=0"])
    train = next(n for n in plan(cfg, "configs/quick.toml").nodes if n.kind == "train")
    assert train.threads == 0 and train.cpus == 1 and not recipe(train).startswith("OMP")
    assert thread_env(train) == {}  # make: the process divides the cores by make's -jN
    assert thread_env(train, reserved=True) == {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def test_an_ensemble_trains_as_one_task_per_member_then_a_merge():
    p = quick_plan("experiment.member_tasks=true")  # quick.toml: 3 members
    root = f"{p.run_dir}/seed_0/ensemble/iter_01"
    made = p.producers()
    merge = made[f"{root}/novice.safetensors"]
    parts = [f"{root}/novice.members/m{k:02d}.safetensors" for k in range(3)]
    assert merge.kind == "merge" and merge.inputs[-3:] == tuple(parts)
    assert merge.args[merge.args.index("--merge") + 1 : merge.args.index("--out")] == tuple(parts)
    prev = f"{p.run_dir}/seed_0/ensemble/iter_00"  # not a folder: the base model
    for k, part in enumerate(parts):
        n = made[part]
        assert n.kind == "train" and n.members == 1 and n.folder == f"{root}/novice.members"
        assert n.args[n.args.index("--member") + 1] == str(k)
        assert n.inputs == merge.inputs[:-3]  # the set, the stamp, the warm start
        assert "--warm-start" in n.args and not prev.endswith(n.output)
    base_parts = [o for o in made if "/base/novice_ensemble.members/" in o]
    assert len(base_parts) == 6  # two seeds x three members
    assert not any(".members/" in o for o in made if "/rg/" in o or "/bc/" in o)  # one network
    cfg = load_config("configs/quick.toml")  # quick.toml: member_tasks = false
    whole = plan(cfg, "configs/quick.toml").producers()[
        f"{p.run_dir}/seed_0/ensemble/iter_01/novice.safetensors"
    ]
    assert whole.kind == "train" and whole.members == 3 and "--member" not in whole.args


def test_the_timing_wrapper_records_a_node_and_keeps_the_exit_status(tmp_path):
    csv_path = tmp_path / "run" / "timings.csv"
    ok = ["--timings", str(csv_path), "--kind", "train", "--output", "run/x", "--members", "3"]
    assert timed.main([*ok, "--", "-c", "import time; time.sleep(0.2)"]) == 0
    bad = ["--timings", str(csv_path), "--kind", "drive", "--output", "run/y"]
    assert timed.main([*bad, "--", "-c", "raise SystemExit(7)"]) == 7
    killed = "import os, signal; os.kill(os.getpid(), signal.SIGTERM)"
    assert timed.main([*bad, "--", "-c", killed]) == 128 + 15  # as the shell reports it
    rows = list(csv.DictReader(csv_path.open()))
    assert [(r["output"], r["kind"], r["members"]) for r in rows] == [("run/x", "train", "3")]
    assert 0.2 <= float(rows[0]["seconds"]) < 5


def test_a_goal_needs_its_chain_and_nothing_else():
    p = quick_plan()
    root = f"{p.run_dir}/seed_1"
    got = [n.output for n in needed(p, ["iter-rg-1"])]  # iter-rg-1 spans every seed
    assert set(got) == {
        f"{s}/{f}"
        for s in (f"{p.run_dir}/seed_0", root)
        for f in ("base/drive.mcap", "base/data/dataset.json", "base/novice_single.safetensors",
                  "rg/iter_01/drive.mcap", "rg/iter_01/data/dataset.json",
                  "rg/iter_01/novice.safetensors", "rg/iter_01/test.mcap")
    }  # fmt: skip
    order = {n.output: i for i, n in enumerate(p.nodes)}
    assert [order[o] for o in got] == sorted(order[o] for o in got)
    with pytest.raises(KeyError, match="unknown goal 'iter-zz-1'"):
        needed(p, ["iter-zz-1"])


def chain() -> list[Node]:
    """a -> b -> d, a -> c -> d; plus the stamp s that a reads."""
    return [
        Node("drive", "a", ("s",), (), "."),
        Node("data", "b", ("a",), (), "."),
        Node("train", "c", ("a",), (), ".", members=3),
        Node("test", "d", ("b", "c"), (), "."),
    ]


def test_stale_follows_make():
    nodes = chain()
    t = {"s": 1, "a": 2, "b": 3, "c": 3, "d": 4}
    assert stale(nodes, t.get) == []
    assert [n.output for n in stale(nodes, {**t, "c": None}.get)] == ["c", "d"]
    assert [n.output for n in stale(nodes, {**t, "s": 9}.get)] == ["a", "b", "c", "d"]
    assert [n.output for n in stale(nodes, {**t, "b": 5}.get)] == ["d"]  # b newer than d
    assert [n.output for n in stale(nodes, {"s": 1}.get)] == ["a", "b", "c", "d"]
    with pytest.raises(FileNotFoundError, match=r"s \(needed by a\) does not exist"):
        stale(nodes, {}.get)


def test_bottom_levels_critical_path_and_list_schedule_by_hand():
    nodes = chain()
    secs = {"a": 2.0, "b": 1.0, "c": 5.0, "d": 1.0}
    assert bottom_levels(nodes, lambda n: secs[n.output]) == {"d": 1, "c": 6, "b": 2, "a": 8}
    assert critical_path(nodes, secs) == (8.0, ["a", "c", "d"])
    # one CPU: everything in a row; two: b runs beside c, the chain a-c-d bounds it
    assert list_schedule(nodes, secs, 1)[0] == 9.0
    makespan, start = list_schedule(nodes, secs, 2)
    assert makespan == 8.0 and start == {"a": 0.0, "c": 2.0, "b": 2.0, "d": 7.0}


def test_a_wide_node_waits_for_room_and_never_deadlocks():
    nodes = [Node("train", "w", (), (), ".", threads=4), Node("drive", "x", (), (), ".")]
    secs = {"w": 3.0, "x": 1.0}
    # the wide node is capped at the machine (2 CPUs) and runs first (higher level)
    assert list_schedule(nodes, secs, 2) == (4.0, {"w": 0.0, "x": 3.0})


def test_costs_are_measured_means_per_kind_and_per_member():
    nodes = chain()
    costs = Costs()
    costs.measured(nodes[2], 30.0)  # 3 members: 10 s each
    costs.measured(Node("train", "e", (), (), "."), 20.0)
    assert costs.seconds["train"] == 15.0 and costs.of(nodes[2]) == 45.0
    costs.seconds.update(drive=2.0, data=1.0, test=1.0)
    # left: chain a(2) c(15*3=45) d(1) = 48; work 49 over 2 CPUs = 24.5; running adds 5
    assert time_left(nodes, costs, 2) == 48.0
    assert time_left(nodes, costs, 2, running_left=5.0) == 53.0
    assert time_left([], costs, 2, running_left=3.0) == 3.0


def test_tally_moves_tasks_and_prints_in_kind_order():
    t = Tally.of(chain())
    t.move("train", t.left, t.running)
    t.move("drive", t.left, t.done)
    assert t.line() == "drive 1/1 · test 0/1 · data 0/1 · train 0/1 (1 running)"
    t.move("train", t.running, t.failed)
    assert "train 0/1 (1 failed)" in t.line()


def test_the_ray_run_submits_the_critical_path_first_within_the_cpus():
    nodes = [*chain(), Node("drive", "z", ("s",), (), ".")]
    run = RayRun(nodes, cpus=lambda: 1.0, gpus=False)
    first = run.next_ready()
    assert first is not None and first.output == "a"  # a starts the longest chain
    run.started("ref-a", first)
    assert run.next_ready() is None  # the one CPU is busy
    run.finished("ref-a", {"rc": 0, "seconds": 1.0, "start": 0.0, "host": "h", "stderr": ""}, None)
    order = []
    while (n := run.next_ready()) is not None:
        order.append(n.output)
        run.started(f"ref-{n.output}", n)
        run.finished(f"ref-{n.output}", {"rc": 0, "seconds": 1.0, "start": 0.0, "host": "h",
                                         "stderr": ""}, None)  # fmt: skip
    assert order == ["c", "b", "d", "z"] and not run.failure


def test_a_failed_task_stops_new_submissions_and_keeps_its_message():
    nodes = chain()
    run = RayRun(nodes, cpus=lambda: 4.0, gpus=True)
    a = run.next_ready()
    assert a is not None and run.options(a) == {"num_cpus": 1, "name": "a"}
    assert run.options(nodes[2])["num_gpus"] == 1  # training gets the GPU when there is one
    run.started("r", a)
    run.finished("r", {"rc": 2, "seconds": 0.1, "start": 0.0, "host": "h",
                       "stderr": "error: a.mcap: not an MCAP file\n"}, None)  # fmt: skip
    assert run.failure == "a: exit status 2\nerror: a.mcap: not an MCAP file"
    assert run.next_ready() is None and run.tally.failed == {"drive": 1}


def test_timings_csv_keeps_earlier_rows_and_replaces_rerun_ones(tmp_path):
    path = tmp_path / "timings.csv"
    first = [Timing("a", "drive", 1.0, 10.0, "h1"), Timing("b", "data", 2.0, 11.0, "h1")]
    write_timings(path, first)
    write_timings(path, [Timing("b", "data", 3.5, 20.0, "h2")])
    assert path.read_text().splitlines() == [
        "output,kind,seconds,started,host,members",
        "a,drive,1.000,10.000,h1,1",
        "b,data,3.500,20.000,h2,1",
    ]


def test_one_measured_seed_stands_in_for_the_others():
    a, r = Measured("drive", 2.0, 1), Measured("report", 1.0, 1)
    got = seed_stand_ins({"seed_0/a": a, "report/report.md": r},
                         ["seed_0/a", "seed_7/a", "seed_7/b", "report/report.md"])  # fmt: skip
    assert got == {"seed_0/a": a, "seed_7/a": a, "report/report.md": r}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "--config", "configs/quick.toml", "--address", "auto"],
         "--address needs --executor ray"),
        (["run", "--config", "configs/quick.toml", "--set", "train.epochs=1"],
         "--set applies to --executor ray only"),
        (["run", "--config", "configs/quick.toml", "--executor", "ray", "iter-zz-9"],
         "unknown goal 'iter-zz-9'"),
        (["run", "--config", "configs/quick.toml", "-j", "0"], "--jobs must be >= 1"),
        (["plan"], "--config FILE is required"),
    ],
)  # fmt: skip
def test_run_refuses_bad_options_with_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_plan_with_timings_prints_the_critical_path_and_run_lengths(tmp_path, capsys):
    cfg = load_config(
        "configs/quick.toml", ["experiment.seeds=[0, 1]", "experiment.member_tasks=true"]
    )
    p = plan(cfg, "configs/quick.toml")
    run = p.run_dir + "/"
    rows = ["output,kind,seconds,started,host,members"]
    rows += [f"{n.output.removeprefix(run)},{n.kind},{2.0 if n.kind == 'train' else 1.0},0,h,"
             f"{n.members}" for n in p.nodes if "/seed_1/" not in n.output]  # fmt: skip
    (tmp_path / "t.csv").write_text("\n".join(rows) + "\n")  # seed 1 takes seed 0's times
    argv = ["plan", "--config", "configs/quick.toml", "--set", "experiment.seeds=[0, 1]",
            "--set", "experiment.member_tasks=true", "--timings", str(tmp_path / "t.csv"),
            "--cpus", "1", "1000"]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out.splitlines()
    goals = needed(p, ["experiment", "report"])  # the default goals: the replays left out
    assert len(goals) == len(p.nodes) - 7  # one replay per algorithm of quick.toml
    work = sum(2.0 if n.kind == "train" else 1.0 for n in goals)
    # the longest chain: base drive, D0, pi_0 (a member's task, then the merge: 1+1+2+1), two
    # iterations of drive, data, member, merge (2 x 5), the last test drive and the report
    # (1+1): 17 s over 14 nodes
    assert (
        out[0] == f"nodes: {len(goals)}; work: {work:.0f} CPU-s; critical path: 17 s over 14 nodes"
    )
    assert out[1] == f"1 CPUs: {work:.0f} s ({17 / work:.2f} of the critical path)"
    assert out[2] == "1000 CPUs: 17 s (1.00 of the critical path)"
    # the same times for a plan with twice the ensemble (3 -> 6 members: the new members take
    # member 0's time) and --scale train=3: a member's task takes 3 x 2 s = 6 s, so the chain
    # is 1+1+6+1 + 2 x (1+1+6+1) + 2 = 29 (the one-network chain: 1+1+6 + 2 x 8 + 2 = 26)
    more = [*argv, "--set", "experiment.ensemble_members=6", "--scale", "train=3"]
    assert main(more) == 0
    assert "critical path: 29 s over 14 nodes" in capsys.readouterr().out
    assert main([*more, "--scale", "trian=3"]) == 2
    assert "kind one of calib, drive, test, data, train, merge" in capsys.readouterr().err


def test_plan_sizes_member_tasks_from_a_run_that_trained_the_ensemble_in_one_task(tmp_path, capsys):
    cfg = load_config("configs/quick.toml", ["experiment.member_tasks=false"])
    p = plan(cfg, "configs/quick.toml")
    run = p.run_dir + "/"
    rows = ["output,kind,seconds,started,host,members"]
    rows += [f"{n.output.removeprefix(run)},{n.kind},{2.0 * n.members if n.kind == 'train' else 1},"
             f"0,h,{n.members}" for n in p.nodes]  # fmt: skip
    (tmp_path / "t.csv").write_text("\n".join(rows) + "\n")  # the ensemble: 3 x 2 s in one task
    argv = ["plan", "--config", "configs/quick.toml", "--set", "experiment.member_tasks=true",
            "--timings", str(tmp_path / "t.csv"), "--cpus", "1000"]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out.splitlines()
    # a member: 6 s / 3 members = 2 s; the merges were never measured: 3 s each (the guess).
    # The chain: 1+1+2+3 + 2 x (1+1+2+3) + 2 = 23 s over 14 nodes. Five merges: the shared
    # base ensemble, and two iterations each of ensemble and rg_doubt (an ensemble novice too)
    assert "critical path: 23 s over 14 nodes" in out[0]
    assert out[1] == "(5 merges not measured: 3 s each)"
    assert out[2] == "1000 CPUs: 23 s (1.00 of the critical path)"


class _FakeRay:
    """Stands in for the ray module: records what ray_session asks of it."""

    def __init__(self) -> None:
        self.calls: list[dict] = []
        self.shut = False

    def init(self, **kwargs) -> None:
        self.calls.append(kwargs)

    def shutdown(self) -> None:
        self.shut = True


def test_a_local_run_starts_its_own_ray_and_never_joins_a_cluster_it_finds(monkeypatch):
    from rgdagger.experiment.ray_executor import ray_session

    fake = _FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.1:6379")  # what another session left behind
    with ray_session(None, 2, dashboard=False):
        pass
    with ray_session("auto", None, dashboard=True):
        pass
    local, cluster = fake.calls
    assert local["address"] == "local" and local["num_cpus"] == 2
    assert local["include_dashboard"] is False and "dashboard_host" not in local
    assert cluster["address"] == "auto" and "num_cpus" not in cluster  # the cluster's own
    assert fake.shut
    with ray_session(None, None, dashboard=True):
        pass
    assert fake.calls[-1]["dashboard_host"] == "127.0.0.1"  # the dashboard on localhost only
