"""What a drive looks like in Rerun, for the replay of a log and the live view of a drive alike.

``entities`` names the entity paths, colours, series and the blueprint; ``sender`` is the one
producer of a drive's entities (the replay feeds it batches read from a log, the live view
steps as they are driven); ``viewer`` starts Rerun viewers and servers; ``live`` streams a
drive while it is driven (``--rerun serve|spawn|connect``).

A layer of its own between collect and datasets (beside train): collect's commands stream
live, evaluate's replay reads logs, and both need the same entities (docs/ARCHITECTURE.md).
"""
