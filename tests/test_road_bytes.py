"""The road's SceneUpdate: the vectorised points field gives protobuf's own bytes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from rgdagger.datasets import records
from rgdagger.datasets.records import road_from_proto, road_to_proto_bytes
from rgdagger.datasets.synthetic import arc_track


def _through_protobuf(track, track_index: int, log_time_ns: int) -> bytes:
    """The same message built field by field and point by point with the protobuf library."""
    update = SceneUpdate()
    if track_index > 0:
        deletion = update.deletions.add()
        records._timestamp(deletion.timestamp, log_time_ns)
        deletion.type = SceneEntityDeletion.ALL
    entity = update.entities.add()
    records._timestamp(entity.timestamp, log_time_ns)
    entity.frame_id = "map"
    entity.id = f"road/{track_index}"
    meta = {
        "track_index": str(track_index), "track_id": track.track_id, "kind": track.kind,
        "seed": str(int(track.seed)), "theme": track.theme, "width": repr(float(track.width)),
        "spacing": repr(float(track.spacing)), "lines": "left,right,centre",
    }  # fmt: skip
    entity.metadata.extend(KeyValuePair(key=k, value=v) for k, v in meta.items())
    left, right = track.edges()
    for name, pts in zip(("left", "right", "centre"), (left, right, track.points), strict=True):
        line = entity.lines.add()
        line.type = line.LINE_STRIP
        line.pose.orientation.w = 1.0
        line.thickness = 0.15 if name != "centre" else 0.08
        line.color.CopyFrom(records._ROAD_COLOURS[name])
        for x, y in pts.tolist():
            line.points.add(x=x, y=y)
    return update.SerializeToString()


@pytest.mark.parametrize("track_index", [0, 1, 7])
def test_the_road_bytes_are_protobufs_own(track_index):
    track = arc_track(track_index, 11)
    t = 1_234_567_890_123
    assert road_to_proto_bytes(track, track_index, t) == _through_protobuf(track, track_index, t)


def test_zero_coordinates_are_left_out_as_protobuf_does_and_minus_zero_kept():
    track = arc_track(0, 2)
    pts = track.points.copy()
    pts[0] = 0.0  # both left out
    pts[1, 0] = -0.0  # kept: its sign bit is set
    pts[2, 1] = 0.0
    track = dataclasses.replace(track, points=pts)
    data = road_to_proto_bytes(track, 0, 0)
    assert data == _through_protobuf(track, 0, 0)
    road = road_from_proto(SceneUpdate.FromString(data))
    assert np.array_equal(road.centre, pts) and np.signbit(road.centre[1, 0])
