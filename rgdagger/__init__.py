"""rgdagger: interactive imitation learning for driving (Reward-Guided DAgger and friends).

Stages, each a subpackage and a command: ``rgdagger.collect`` (simulator, experts,
decision rules, rollouts), ``rgdagger.datasets`` (the MCAP log and the aggregator),
``rgdagger.train`` (the novice) and ``rgdagger.evaluate`` (tables, plots, Rerun replay).
"""

__version__ = "0.1.0"
