"""The TCP bridge: an outside simulator drives the unchanged collection loop over a socket.

The thesis's simulator (VBS3) computed the RG-DAgger signals itself and sent them to the
Python side over TCP (section 3.1). Here the toolkit is the server and the simulator the
client; the protocol (framing, messages, fields, versioning, an example exchange) is
described in ``docs/BRIDGE_PROTOCOL.md``.

Modules, lowest first: :mod:`.protocol` (framing, types, errors, versions), :mod:`.messages`
(typed messages and their header codecs), :mod:`.images` (the camera frame a message
carries), :mod:`.transport` (framed messages over a socket, with limits and deadlines),
:mod:`.server` (the toolkit's end: ``BridgeServer``), :mod:`.client` (the simulator's end:
``ReferenceSimulator``) and :mod:`.cli` (``rgdagger-bridge serve|client``).
"""
