from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Controller(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CONTROLLER_UNSPECIFIED: _ClassVar[Controller]
    CONTROLLER_EXPERT: _ClassVar[Controller]
    CONTROLLER_NOVICE: _ClassVar[Controller]

class EventKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    EVENT_KIND_UNSPECIFIED: _ClassVar[EventKind]
    EVENT_KIND_TRACK_START: _ClassVar[EventKind]
    EVENT_KIND_TRACK_END: _ClassVar[EventKind]
    EVENT_KIND_FALL: _ClassVar[EventKind]
    EVENT_KIND_RESET: _ClassVar[EventKind]
    EVENT_KIND_TAKEOVER: _ClassVar[EventKind]
    EVENT_KIND_HANDBACK: _ClassVar[EventKind]
CONTROLLER_UNSPECIFIED: Controller
CONTROLLER_EXPERT: Controller
CONTROLLER_NOVICE: Controller
EVENT_KIND_UNSPECIFIED: EventKind
EVENT_KIND_TRACK_START: EventKind
EVENT_KIND_TRACK_END: EventKind
EVENT_KIND_FALL: EventKind
EVENT_KIND_RESET: EventKind
EVENT_KIND_TAKEOVER: EventKind
EVENT_KIND_HANDBACK: EventKind

class StepRecord(_message.Message):
    __slots__ = ("track_index", "track_id", "step", "track_step", "sim_time", "controller", "expert_queried", "expert_steer", "novice_mean", "novice_var", "novice_p_unsafe", "applied_steer", "boundary_distance", "lateral_offset", "heading_error", "signal_lane", "signal_orient", "rule_z", "rule_beta", "rule_discrepancy", "rule_doubt", "rule_p", "rule_safety", "x", "y", "yaw", "speed", "fall", "wall_time")
    TRACK_INDEX_FIELD_NUMBER: _ClassVar[int]
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    TRACK_STEP_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    CONTROLLER_FIELD_NUMBER: _ClassVar[int]
    EXPERT_QUERIED_FIELD_NUMBER: _ClassVar[int]
    EXPERT_STEER_FIELD_NUMBER: _ClassVar[int]
    NOVICE_MEAN_FIELD_NUMBER: _ClassVar[int]
    NOVICE_VAR_FIELD_NUMBER: _ClassVar[int]
    NOVICE_P_UNSAFE_FIELD_NUMBER: _ClassVar[int]
    APPLIED_STEER_FIELD_NUMBER: _ClassVar[int]
    BOUNDARY_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    LATERAL_OFFSET_FIELD_NUMBER: _ClassVar[int]
    HEADING_ERROR_FIELD_NUMBER: _ClassVar[int]
    SIGNAL_LANE_FIELD_NUMBER: _ClassVar[int]
    SIGNAL_ORIENT_FIELD_NUMBER: _ClassVar[int]
    RULE_Z_FIELD_NUMBER: _ClassVar[int]
    RULE_BETA_FIELD_NUMBER: _ClassVar[int]
    RULE_DISCREPANCY_FIELD_NUMBER: _ClassVar[int]
    RULE_DOUBT_FIELD_NUMBER: _ClassVar[int]
    RULE_P_FIELD_NUMBER: _ClassVar[int]
    RULE_SAFETY_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    SPEED_FIELD_NUMBER: _ClassVar[int]
    FALL_FIELD_NUMBER: _ClassVar[int]
    WALL_TIME_FIELD_NUMBER: _ClassVar[int]
    track_index: int
    track_id: str
    step: int
    track_step: int
    sim_time: float
    controller: Controller
    expert_queried: bool
    expert_steer: float
    novice_mean: float
    novice_var: float
    novice_p_unsafe: float
    applied_steer: float
    boundary_distance: float
    lateral_offset: float
    heading_error: float
    signal_lane: float
    signal_orient: float
    rule_z: float
    rule_beta: float
    rule_discrepancy: float
    rule_doubt: float
    rule_p: float
    rule_safety: float
    x: float
    y: float
    yaw: float
    speed: float
    fall: bool
    wall_time: float
    def __init__(self, track_index: _Optional[int] = ..., track_id: _Optional[str] = ..., step: _Optional[int] = ..., track_step: _Optional[int] = ..., sim_time: _Optional[float] = ..., controller: _Optional[_Union[Controller, str]] = ..., expert_queried: _Optional[bool] = ..., expert_steer: _Optional[float] = ..., novice_mean: _Optional[float] = ..., novice_var: _Optional[float] = ..., novice_p_unsafe: _Optional[float] = ..., applied_steer: _Optional[float] = ..., boundary_distance: _Optional[float] = ..., lateral_offset: _Optional[float] = ..., heading_error: _Optional[float] = ..., signal_lane: _Optional[float] = ..., signal_orient: _Optional[float] = ..., rule_z: _Optional[float] = ..., rule_beta: _Optional[float] = ..., rule_discrepancy: _Optional[float] = ..., rule_doubt: _Optional[float] = ..., rule_p: _Optional[float] = ..., rule_safety: _Optional[float] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., yaw: _Optional[float] = ..., speed: _Optional[float] = ..., fall: _Optional[bool] = ..., wall_time: _Optional[float] = ...) -> None: ...

class DriveEvent(_message.Message):
    __slots__ = ("kind", "sim_time", "track_index", "step", "detail")
    KIND_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    TRACK_INDEX_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    kind: EventKind
    sim_time: float
    track_index: int
    step: int
    detail: str
    def __init__(self, kind: _Optional[_Union[EventKind, str]] = ..., sim_time: _Optional[float] = ..., track_index: _Optional[int] = ..., step: _Optional[int] = ..., detail: _Optional[str] = ...) -> None: ...
