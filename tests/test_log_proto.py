"""The committed rgdagger_log_v1_pb2 module is what protoc makes of the committed .proto."""

from __future__ import annotations

import ast
import subprocess
import sys
import types
import typing
from pathlib import Path

import pytest

from rgdagger.datasets.proto import rgdagger_log_v1_pb2 as pb
from rgdagger.datasets.records import OPTIONAL_STEP_FIELDS, SCHEMA_MAJOR, STEP_FIELDS, StepRecord

PROTO_DIR = Path(__file__).resolve().parents[1] / "datasets" / "proto"


def _embedded_descriptor(module_source: str) -> bytes:
    """The serialized FileDescriptorProto a generated *_pb2.py passes to AddSerializedFile."""
    for node in ast.walk(ast.parse(module_source)):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "AddSerializedFile"
        ):
            return ast.literal_eval(node.args[0])
    raise AssertionError("no AddSerializedFile call in the generated module")


def test_regenerating_the_proto_gives_the_committed_descriptor(tmp_path):
    pytest.importorskip("grpc_tools")
    proc = subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", f"-I{PROTO_DIR}",
         f"--python_out={tmp_path}", str(PROTO_DIR / "rgdagger_log_v1.proto")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    fresh = _embedded_descriptor((tmp_path / "rgdagger_log_v1_pb2.py").read_text())
    committed = _embedded_descriptor((PROTO_DIR / "rgdagger_log_v1_pb2.py").read_text())
    assert fresh == committed
    assert committed == pb.DESCRIPTOR.serialized_pb  # and that is what is imported


def test_package_carries_the_major_version():
    assert pb.DESCRIPTOR.package == f"rgdagger.log.v{SCHEMA_MAJOR}"
    assert pb.StepRecord.DESCRIPTOR.full_name == f"rgdagger.log.v{SCHEMA_MAJOR}.StepRecord"


def test_every_nullable_step_field_is_proto3_optional():
    fields = pb.StepRecord.DESCRIPTOR.fields_by_name
    assert set(fields) == set(STEP_FIELDS)
    for name in STEP_FIELDS:
        assert fields[name].has_presence == (name in OPTIONAL_STEP_FIELDS), name


def test_optional_step_fields_come_from_the_proto_and_match_the_record_type():
    """OPTIONAL_STEP_FIELDS is derived from the descriptor; the dataclass must agree (a field
    is ``X | None`` exactly when the proto declares it ``optional``)."""
    assert OPTIONAL_STEP_FIELDS == (
        "expert_steer", "novice_mean", "novice_var", "novice_p_unsafe",
        "rule_z", "rule_beta", "rule_discrepancy", "rule_doubt", "rule_p", "rule_safety",
    )  # fmt: skip
    hints = typing.get_type_hints(StepRecord)
    nullable = tuple(
        name
        for name in STEP_FIELDS
        if isinstance(hints[name], types.UnionType) and type(None) in typing.get_args(hints[name])
    )
    assert nullable == OPTIONAL_STEP_FIELDS
