"""The operator's TUI (Textual): a passive view of the swarm and the operator's commands.

``model`` turns the runner's status and the ground station's vehicle table into one
immutable :class:`~swarmgcs.tui.model.Snapshot`; ``widgets`` draw a snapshot (header,
plots, map, vehicle table, events); ``app`` reads a snapshot on a 5 Hz timer and sends
every operator command through ``runner.request`` (``swarmgcs fly --tui``) or, without
a mission, through :class:`~swarmgcs.tui.monitor.LinkCommands` (``swarmgcs tui``).
"""
