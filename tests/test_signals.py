"""signalLane and signalOrient exactly as Table 3.1, at every layer boundary and bin edge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rgdagger.collect.geometry import Projection
from rgdagger.collect.signals import (
    Signals,
    compute_signals,
    lane_radii,
    signal_lane,
    signal_lane_array,
    signal_orient,
    signal_orient_array,
)
from rgdagger.config.collect import SignalsConfig

CFG = SignalsConfig()
W = 3.1
PROBS = CFG.lane_probs
EDGES, OPROBS = CFG.orient_edges_deg, CFG.orient_probs


def test_layer_radii_every_tenth_of_the_road_width():
    assert lane_radii(W, 10) == pytest.approx([0.31 * (k + 1) for k in range(10)])


@pytest.mark.parametrize("k", range(10))
def test_lane_exactly_at_each_layer_and_just_beyond(k):
    r = (k + 1) * W / 10
    assert signal_lane(r, W, PROBS) == PROBS[k]  # layer k just reaches the boundary
    assert signal_lane(round(r, 2), W, PROBS) == PROBS[k]  # 0.93 typed by hand, too
    beyond = PROBS[k + 1] if k < 9 else 0.0
    assert signal_lane(r + 1e-6, W, PROBS) == beyond  # layer k falls short: the next one


@pytest.mark.parametrize(
    ("distance", "expected"),
    [
        (0.0, 1.0),  # on the edge
        (-0.4, 1.0),  # off the road: the innermost layer is already over the edge
        (0.2, 1.0),
        (0.62, 1.0),
        (0.7, 1.0),
        (0.93, 1.0),
        (1.0, 0.7),
        (1.24, 0.7),
        (1.3, 0.6),
        (W / 2, 0.6),  # on the centreline of a 3.1 m road: layer 5 (radius 1.55) reaches
        (2.0, 0.4),
        (3.0, 0.1),
        (3.1, 0.1),
        (3.2, 0.0),  # farther than the outermost layer
    ],
)
def test_lane_decision_table(distance, expected):
    assert signal_lane(distance, W, PROBS) == expected


@pytest.mark.parametrize(
    ("degrees", "expected"),
    [
        (0.0, 0.0),
        (24.999, 0.0),
        (25.0, 0.4),
        (30.0, 0.4),
        (44.999, 0.4),
        (45.0, 0.5),
        (54.999, 0.5),
        (55.0, 1.0),
        (90.0, 1.0),
        (180.0, 1.0),
    ],
)
def test_orient_bin_edges(degrees, expected):
    assert signal_orient(math.radians(degrees), EDGES, OPROBS) == expected
    assert signal_orient(-math.radians(degrees), EDGES, OPROBS) == expected


def test_arrays_match_scalars():
    d = np.concatenate([np.linspace(-1, 3.5, 901), [(k + 1) * W / 10 for k in range(10)]])
    assert np.array_equal(signal_lane_array(d, W, PROBS), [signal_lane(x, W, PROBS) for x in d])
    h = np.radians(np.concatenate([np.linspace(-180, 180, 721), [25, 45, 55, -25, -45, -55]]))
    assert np.array_equal(
        signal_orient_array(h, EDGES, OPROBS), [signal_orient(x, EDGES, OPROBS) for x in h]
    )


def test_tables_are_configurable():
    probs = (0.9, 0.5, 0.25)
    # three layers on a 3 m road: radii 1, 2, 3
    assert [signal_lane(d, 3.0, probs) for d in (0.5, 1.0, 1.5, 2.0, 2.9, 3.01)] == [
        0.9,
        0.9,
        0.5,
        0.5,
        0.25,
        0.0,
    ]
    edges, oprobs = (10.0, 80.0), (0.3, 0.8)
    assert [signal_orient(math.radians(a), edges, oprobs) for a in (5, 10, 79, 80, 170)] == [
        0.0,
        0.3,
        0.3,
        0.8,
        0.8,
    ]


def test_compute_signals_from_projection():
    p = Projection(12, 6.0, -0.6, 0.1, math.radians(-50), W / 2 - 0.6)
    # default span = half the width: layers every 0.155 m; 0.95 m to the edge is first
    # reached by the 7th layer (1.085 m)
    sig = compute_signals(p, W, CFG)
    assert sig == Signals(W / 2 - 0.6, -0.6, math.radians(-50), 0.4, 0.5)
    # the literal reading (layers every roadWidth/10 = 0.31 m): the 4th layer (1.24 m)
    literal = SignalsConfig(lane_span="width")
    assert compute_signals(p, W, literal).signal_lane == 0.7
    # a centred car: the outermost layer (0.1) by default, layer 5 (0.6) in the literal reading
    centred = Projection(12, 6.0, 0.0, 0.1, 0.0, W / 2)
    assert compute_signals(centred, W, CFG).signal_lane == 0.1
    assert compute_signals(centred, W, literal).signal_lane == 0.6
    sig = compute_signals(p, W, SignalsConfig(lane_probs=(0.2,) * 10, orient_probs=(0, 0, 0)))
    assert sig.signal_lane == 0.2 and sig.signal_orient == 0.0


def test_bad_values_name_the_value():
    with pytest.raises(ValueError, match=r"boundary_distance must be a finite number, got nan"):
        signal_lane(float("nan"), W, PROBS)
    with pytest.raises(ValueError, match=r"heading_error must be a finite number, got inf"):
        signal_orient(float("inf"), EDGES, OPROBS)
    with pytest.raises(ValueError, match=r"road width must be a positive number, got -1"):
        signal_lane(0.5, -1.0, PROBS)
    with pytest.raises(ValueError, match=r"NaN"):
        signal_lane_array(np.array([0.1, np.nan]), W, PROBS)


def test_config_validation():
    with pytest.raises(ValueError, match=r"signals.lane_probs: 1.5 is not a probability"):
        SignalsConfig(lane_probs=(1.5,))
    with pytest.raises(ValueError, match=r"ascending"):
        SignalsConfig(orient_edges_deg=(45.0, 25.0, 55.0))
    with pytest.raises(ValueError, match=r"equal length"):
        SignalsConfig(orient_probs=(0.4, 0.5))
    with pytest.raises(ValueError, match=r"signals.orient_edges_deg: 200"):
        SignalsConfig(orient_edges_deg=(25.0, 45.0, 200.0))
