"""The session log: one MCAP file per drive, written step by step, read back typed.

Channels (all protobuf, schemas embedded as FileDescriptorSets; declared in ``log_channels``):

- ``/camera/front`` ``foxglove.CompressedImage`` (JPEG or PNG), one per step
- ``/drive/step`` ``rgdagger.log.v1.StepRecord``, one per step
- ``/drive/event`` ``rgdagger.log.v1.DriveEvent`` (track start/end, fall, reset, takeover,
  handback)
- ``/vehicle/pose`` ``foxglove.PoseInFrame`` in frame ``map``, one per step
- ``/map/road`` ``foxglove.SceneUpdate``, once per track (edges and centreline)

``log_time`` is the simulation clock in ns (monotonic; tracks laid end to end), ``publish_time``
the wall clock; the MCAP ``sequence`` of per-step messages is the global step index. Writing goes
to ``NAME.partial``, renamed to ``NAME`` on a clean close; chunks close every
``LogConfig.chunk_seconds`` of simulation time, so a killed writer loses at most that much.

This module is the log's public face: the writer (``log_writer``), the reader (``log_reader``),
the channel declarations (``log_channels``) and the record types (``records``).
"""

from __future__ import annotations

from rgdagger.datasets.log_channels import (
    CAMERA_FRAME_ID,
    CHANNEL_SCHEMA_KEY,
    CHANNELS,
    MAP_FRAME_ID,
    TOPIC_CAMERA,
    TOPIC_EVENT,
    TOPIC_POSE,
    TOPIC_ROAD,
    TOPIC_STEP,
    TOPICS,
    Channel,
)
from rgdagger.datasets.log_reader import (
    STEPS_SCHEMA,
    ChannelInfo,
    LogReader,
    LogWarning,
    ReadReport,
    read_metadata,
    steps_to_frame,
)
from rgdagger.datasets.log_writer import AUTOMATIC_EVENTS, LogWriter
from rgdagger.datasets.records import (
    SCHEMA_VERSION,
    Attachment,
    Controller,
    DriveEvent,
    EventKind,
    NoviceCheckpoint,
    RoadRecord,
    RunMetadata,
    StepRecord,
    TrackInfo,
)

__all__ = [
    "AUTOMATIC_EVENTS",
    "CAMERA_FRAME_ID",
    "CHANNELS",
    "CHANNEL_SCHEMA_KEY",
    "MAP_FRAME_ID",
    "SCHEMA_VERSION",
    "STEPS_SCHEMA",
    "TOPICS",
    "TOPIC_CAMERA",
    "TOPIC_EVENT",
    "TOPIC_POSE",
    "TOPIC_ROAD",
    "TOPIC_STEP",
    "Attachment",
    "Channel",
    "ChannelInfo",
    "Controller",
    "DriveEvent",
    "EventKind",
    "LogReader",
    "LogWarning",
    "LogWriter",
    "NoviceCheckpoint",
    "ReadReport",
    "RoadRecord",
    "RunMetadata",
    "StepRecord",
    "TrackInfo",
    "read_metadata",
    "steps_to_frame",
]
