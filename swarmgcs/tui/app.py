"""The operator's TUI: one screen of the swarm at a glance, and the operator's commands.

Passive view: a 5 Hz timer takes one :class:`~swarmgcs.tui.model.Snapshot` from the
source and hands it to every widget; nothing else reads the runner or the link. Commands
(keys, buttons, the command palette) become a :class:`~swarmgcs.operator.Request` passed to
``commands.request`` -- the runner's own queue, the path the CLI's Ctrl-C takes -- or,
without a mission, :class:`~swarmgcs.tui.commands.LinkCommands`. The runner runs in its
own asyncio task beside the app (:func:`fly_with_tui`), so closing or crashing the TUI
never stops the mission: the vehicles are then held and landed as on Ctrl-C.

Keys: p pause, r resume, n skip stage, l land all, h RTL all, L / H land / RTL the
selected vehicles, D disarm the selected, q quit, ctrl+c interrupt (as the CLI's Ctrl-C),
ctrl+p the command palette; in the table space selects, a selects the vehicles in
trouble, escape clears, s / S sort. Dialogs: y confirms, escape cancels.
"""

from __future__ import annotations

import asyncio
import os
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

from textual import events
from textual.app import App, ComposeResult, SystemCommand
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.message import Message
from textual.screen import ModalScreen, Screen
from textual.widgets import Button, Footer, Label, Static

from swarmgcs.operator import Command, Request

from .commands import LinkCommands
from .model import Snapshot, SnapshotSource, compact_ids
from .widgets import EventPane, StatusBar, SwarmMap, TimePlot, VehicleGrid

__all__ = ["FLY_COMMANDS", "ConfirmScreen", "FlySession", "SwarmApp", "fly_with_tui"]

FLY_COMMANDS = frozenset(Command)
"""Everything an operator may ask of a running mission."""


class Commands(Protocol):
    def request(self, req: Request) -> None: ...


@dataclass(frozen=True)
class Choice:
    result: str
    label: str
    key: str
    variant: str = "primary"


class ConfirmScreen(ModalScreen[str | None]):
    """Ask before acting: each choice has a button and a key; escape (or n) cancels."""

    DEFAULT_CSS = """
    ConfirmScreen { align: center middle; }
    ConfirmScreen #dialog { width: 76; height: auto; border: thick $warning;
                            padding: 1 2; background: $surface; }
    ConfirmScreen #title { text-style: bold; margin-bottom: 1; }
    ConfirmScreen #buttons { height: auto; margin-top: 1; }
    ConfirmScreen Button { margin-right: 1; }
    """
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "choose('')", "Cancel"),
        Binding("n", "choose('')", show=False),
    ]

    def __init__(self, title: str, body: str, choices: Iterable[Choice],
                 focus: str | None = None) -> None:
        super().__init__()
        self.title_text, self.body = title, body
        self.choices = list(choices)
        self.focus_result = focus

    def compose(self) -> ComposeResult:
        with Vertical(id="dialog"):
            yield Label(self.title_text, id="title")
            yield Static(self.body, id="body")
            with Horizontal(id="buttons"):
                for k, c in enumerate(self.choices):
                    yield Button(f"{c.label} ({c.key})", variant=c.variant, id=f"choice-{k}")
                yield Button("Cancel (esc)", id="cancel")

    def on_mount(self) -> None:
        target = "#cancel"
        for k, c in enumerate(self.choices):
            if c.result == self.focus_result:
                target = f"#choice-{k}"
        self.query_one(target, Button).focus()

    def on_key(self, event: events.Key) -> None:
        for c in self.choices:
            if event.key == c.key or event.character == c.key:
                event.stop()
                event.prevent_default()
                self.dismiss(c.result)
                return

    def on_button_pressed(self, event: Button.Pressed) -> None:
        event.stop()
        bid = event.button.id or ""
        self.dismiss(self.choices[int(bid.split("-")[1])].result if bid.startswith("choice-")
                     else None)

    def action_choose(self, result: str) -> None:
        self.dismiss(result or None)


class MissionEnded(Message):
    pass


class SwarmApp(App[Any]):
    """The operator's screen over a snapshot source, sending commands to ``commands``."""

    TITLE = "swarmgcs"
    CSS = """
    #top { height: 3fr; }
    #plots { width: 2fr; }
    SwarmMap { width: 3fr; }
    #bottom { height: 2fr; }
    VehicleGrid { width: 3fr; }
    EventPane { width: 2fr; }
    """
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("p", "pause", "Pause"),
        Binding("r", "resume", "Resume"),
        Binding("n", "skip", "Skip stage"),
        Binding("l", "land_all", "Land all"),
        Binding("h", "rtl_all", "RTL all"),
        Binding("L", "land_selected", "Land sel."),
        Binding("H", "rtl_selected", "RTL sel."),
        Binding("D", "disarm_selected", "Disarm sel."),
        Binding("q", "quit", "Quit"),
        Binding("ctrl+q", "quit", show=False, priority=True),
        Binding("ctrl+c", "interrupt", show=False, priority=True),
    ]
    _ACTION_COMMAND: ClassVar[dict[str, Command]] = {
        "pause": Command.PAUSE,
        "resume": Command.RESUME,
        "skip": Command.SKIP,
        "land_all": Command.LAND_ALL,
        "rtl_all": Command.RTL_ALL,
        "land_selected": Command.LAND,
        "rtl_selected": Command.RTL,
        "disarm_selected": Command.DISARM,
    }

    def __init__(
        self,
        source: SnapshotSource,
        commands: Commands,
        *,
        allowed: frozenset[Command] = FLY_COMMANDS,
        runner_task: asyncio.Task[dict[str, Any]] | None = None,
        after_commands: LinkCommands | None = None,
        on_interrupt: Callable[[], None] | None = None,
        linger: bool | None = None,
        refresh_hz: float = 5.0,
        allow_force_disarm: bool | None = None,
    ) -> None:
        super().__init__()
        self.source = source
        self.commands = commands
        self.allowed = frozenset(allowed)
        self.runner_task = runner_task
        self.after_commands = after_commands
        self.on_interrupt = on_interrupt
        self.linger = linger
        self.refresh_hz = refresh_hz
        self.allow_force = (Command.DISARM in self.allowed and source.mode == "fly"
                            if allow_force_disarm is None else allow_force_disarm)
        self.snap: Snapshot | None = None
        self.summary: dict[str, Any] | None = None
        self.quit_early = False
        """The operator quit or interrupted while the mission was running."""
        self.frames = 0
        self.paced = True
        """Pace the frames on the runner's ticks (False: a plain timer; for the benchmark)."""
        self._quit_when_done = False

    # ---- layout and the 5 Hz view update
    def compose(self) -> ComposeResult:
        yield StatusBar()
        with Horizontal(id="top"):
            yield SwarmMap()
            with Vertical(id="plots"):
                yield TimePlot("formation error (m)", ["green3", "yellow"], id="error")
                yield TimePlot("min separation (m)", ["cyan"], id="separation")
        with Horizontal(id="bottom"):
            yield VehicleGrid()
            yield EventPane()
        yield Footer()

    def on_mount(self) -> None:
        if self.linger is None:
            self.linger = not self.is_headless
        self._status = self.query_one(StatusBar)
        self._map = self.query_one(SwarmMap)
        self._grid = self.query_one(VehicleGrid)
        self._error = self.query_one("#error", TimePlot)
        self._separation = self.query_one("#separation", TimePlot)
        self._events = self.query_one(EventPane)
        self._legend: tuple[float, float] | None = None
        self._grid.focus()
        self.refresh_view()
        ticks = getattr(self.source, "ticks", None)
        period = getattr(self.source, "tick_period_wall", None)
        if ticks is not None and period and self.paced:
            self.run_worker(self._paced_frames(ticks, float(period)), name="view",
                            group="view", exclusive=True)
        else:
            self.set_interval(1.0 / self.refresh_hz, self.refresh_view, name="view")
        if self.runner_task is not None:
            self.runner_task.add_done_callback(lambda _t: self.post_message(MissionEnded()))

    def refresh_view(self) -> None:
        """Take one snapshot and give it to every widget (the only read of the model)."""
        snap = self.source.snapshot()
        self.snap = snap
        self.frames += 1
        self._status.show(snap)
        self._grid.show(snap)
        self._map.show(snap, frozenset(self._grid.selected), self._grid.cursor_sysid)
        h = snap.history
        self._error.show(h.t, [h.rms_m, h.max_m], [snap.tolerance_m])
        self._separation.show(h.t, [h.min_sep_m], [snap.abort_sep_m], lower=[True])
        self._events.show(snap)
        legend = (snap.tolerance_m, snap.abort_sep_m)
        if legend != self._legend:
            self._legend = legend
            tol = f"{snap.tolerance_m:g} m" if snap.tolerance_m == snap.tolerance_m else "-"
            self._error.border_subtitle = (
                f"[green3]━ RMS[/] [yellow]━ max[/] [red]┄ tolerance {tol}[/]")
            self._separation.border_subtitle = (
                f"[cyan]━ nearest pair[/] [red]┄ abort {snap.abort_sep_m:g} m[/]")

    async def _paced_frames(self, ticks: Callable[[], int], period_wall: float) -> None:
        """Refresh at ``refresh_hz``, each frame just after a runner tick has finished.

        Textual paints on the event loop the runner ticks on, so a frame painted when a
        tick is due would delay that tick by the whole frame (tens of ms at 200 vehicles).
        Right after a tick the next one is a full period away: the frame (snapshot, widgets,
        compositor, terminal output) is drawn in that slack and the tick never waits. With
        T = 0.1 s and 5 Hz that is every second tick. While the runner does not tick
        regularly (commands being acknowledged, landing) the frames keep time alone.
        """
        gap = 1.0 / self.refresh_hz
        pw = min(period_wall, gap / 2.0)
        poll = min(0.002, pw / 10.0)
        regular = False
        clock = asyncio.get_running_loop().time  # the loop's clock (swarmgcs/clock.py)
        while True:
            self.refresh_view()
            t_frame = clock()
            await asyncio.sleep(max(0.0, gap - pw / 2.0 - (clock() - t_frame)))
            seen = ticks()
            limit = t_frame + (gap + pw / 2.0 if regular else gap)
            while ticks() == seen and clock() < limit:
                await asyncio.sleep(poll)
            regular = ticks() != seen

    def on_vehicle_grid_selection_changed(self, _msg: VehicleGrid.SelectionChanged) -> None:
        if self.snap is not None:
            self._map.show(self.snap, frozenset(self._grid.selected), self._grid.cursor_sysid)

    # ---- the mission's end
    @property
    def mission_running(self) -> bool:
        return self.runner_task is not None and not self.runner_task.done()

    def on_mission_ended(self, _msg: MissionEnded) -> None:
        task = self.runner_task
        assert task is not None
        error = None
        if task.cancelled():
            error = "cancelled"
        elif task.exception() is not None:
            error = f"{type(task.exception()).__name__}: {task.exception()}"
        else:
            self.summary = task.result()
        finish = getattr(self.source, "finish", None)
        if finish is not None:
            finish(self.summary, error)
        if self.after_commands is not None:
            self.commands = self.after_commands
            self.allowed = self.after_commands.allowed
            self.allow_force = False
            self.refresh_bindings()
        self.refresh_view()
        result = error or (self.summary or {}).get("result")
        if result == "interrupted by the operator":  # Ctrl-C or SIGTERM: stop, as the CLI does
            self.quit_early = self._quit_when_done = True
        if self._quit_when_done or not self.linger:
            self.exit(self.summary)
            return
        self.notify(f"mission ended: {result}. q quits.", timeout=10,
                    severity="information" if result == "ok" else "warning")

    # ---- command plumbing
    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        command = self._ACTION_COMMAND.get(action)
        return command is None or command in self.allowed

    def send(self, req: Request, what: str) -> None:
        """The one way a command leaves the TUI: ``commands.request`` (the runner's queue)."""
        if req.command not in self.allowed:
            self.notify(f"{what}: not available here", severity="warning")
            return
        self.commands.request(req)
        note = getattr(self.source, "note", None)
        if note is not None:
            note(f"operator: {what}")
        self.notify(f"sent: {what}")

    def confirm(self, title: str, body: str, choices: list[Choice],
                then: Callable[[str], None], focus: str | None = None) -> None:
        def done(result: str | None) -> None:
            if result:
                then(result)

        self.push_screen(ConfirmScreen(title, body, choices, focus), done)

    def _n(self) -> int:
        return self.snap.n if self.snap is not None else 0

    def _targets(self) -> list[int]:
        return self._grid.targets

    # ---- operator commands (keys, buttons and the command palette all land here)
    def action_pause(self) -> None:
        self.send(Request(Command.PAUSE), "pause (hold every vehicle)")

    def action_resume(self) -> None:
        self.send(Request(Command.RESUME), "resume")

    def action_skip(self) -> None:
        stage = self.snap.stage if self.snap is not None else "?"
        self.confirm(f"Skip stage '{stage}'?", "The mission goes on with the next stage.",
                     [Choice("skip", "Skip stage", "y", "warning")],
                     lambda _r: self.send(Request(Command.SKIP), f"skip stage '{stage}'"),
                     focus="skip")

    def action_land_all(self) -> None:
        self.confirm(f"Land all {self._n()} vehicles?",
                     "Every vehicle is held, then lands where it is; the mission ends.",
                     [Choice("land", "Land all", "y", "warning")],
                     lambda _r: self.send(Request(Command.LAND_ALL), "land all"), focus="land")

    def action_rtl_all(self) -> None:
        self.confirm(f"Return all {self._n()} vehicles to launch?",
                     "Every vehicle is held, then flies home and lands; the mission ends.",
                     [Choice("rtl", "RTL all", "y", "warning")],
                     lambda _r: self.send(Request(Command.RTL_ALL), "RTL all"), focus="rtl")

    def _selected_command(self, command: Command, verb: str) -> None:
        ids = self._targets()
        if not ids:
            self.notify("no vehicle selected (space selects)", severity="warning")
            return
        names = compact_ids(ids, limit=12)
        self.confirm(f"{verb} vehicles {names}?",
                     f"{len(ids)} vehicle(s) leave the mission; the others fly on.",
                     [Choice("go", verb, "y", "warning")],
                     lambda _r: self.send(Request(command, tuple(ids)), f"{verb} {names}"),
                     focus="go")

    def action_land_selected(self) -> None:
        self._selected_command(Command.LAND, "Land")

    def action_rtl_selected(self) -> None:
        self._selected_command(Command.RTL, "RTL")

    def action_disarm_selected(self) -> None:
        ids = self._targets()
        snap = self.snap
        if not ids or snap is None:
            self.notify("no vehicle selected (space selects)", severity="warning")
            return
        rows = {int(s): i for i, s in enumerate(snap.sysid.tolist())}
        air = [s for s in ids if s in rows and not snap.on_ground[rows[s]]]
        ground = [s for s in ids if s not in air]
        names = compact_ids(ids, limit=12)

        def go(result: str) -> None:
            if result == "force":
                self.send(Request(Command.DISARM, tuple(ids), force=True),
                          f"FORCE disarm {names}")
            else:
                self.send(Request(Command.DISARM, tuple(ground)),
                          f"disarm {compact_ids(ground, limit=12)}")

        if not air:
            self.confirm(f"Disarm vehicles {names}?", "They are on the ground.",
                         [Choice("ground", "Disarm", "y", "warning")], go, focus="ground")
            return
        choices = []
        if ground:
            choices.append(Choice("ground", f"Disarm the {len(ground)} on the ground", "g",
                                  "warning"))
        body = (f"Vehicles {compact_ids(air, limit=12)} are in the air: disarming stops "
                "their motors and they fall.")
        if self.allow_force:
            choices.append(Choice("force", f"FORCE disarm all {len(ids)}", "f", "error"))
        else:
            body += " Forced disarm needs a running mission; land them first."
        if not choices:
            self.notify(body, severity="warning", timeout=8)
            return
        self.confirm(f"Disarm vehicles {names}?", body, choices, go, focus=None)

    def action_interrupt(self) -> None:
        """ctrl+c: what Ctrl-C does to ``swarmgcs fly`` (hold, then land or RTL as the
        mission's safety.end says), then close when the vehicles are down."""
        if not self.mission_running:
            self.action_quit()
            return
        self.quit_early = self._quit_when_done = True
        if self.on_interrupt is not None:
            self.on_interrupt()
        else:
            self.commands.request(Request(Command.INTERRUPT))
        self.notify("interrupted: holding, then bringing every vehicle down; "
                    "the TUI closes when they are down", timeout=10)

    async def action_quit(self) -> None:
        """Quit: ask what to do with vehicles still armed or in the air (as they are now)."""
        self.refresh_view()
        snap = self.snap
        up = snap.armed_or_flying_ids() if snap is not None else []
        if self.mission_running:
            if not up:
                self.quit_early = self._quit_when_done = True
                self.commands.request(Request(Command.INTERRUPT))
                return
            self.confirm(
                f"{len(up)} vehicles are armed or in the air",
                "The mission cannot go on without the TUI. Bring them down, then quit?",
                [Choice("land", "Land all and quit", "l", "warning"),
                 Choice("rtl", "RTL all and quit", "h", "warning")],
                self._quit_with, focus="land")
            return
        if up and Command.LAND_ALL in self.allowed:
            self.confirm(
                f"{len(up)} vehicles are armed or in the air",
                "Land them, send them home, or leave them as they are (their autopilots "
                "fly on in their present modes)?",
                [Choice("land", "Land all and quit", "l", "warning"),
                 Choice("rtl", "RTL all and quit", "h", "warning"),
                 Choice("leave", "Leave them and quit", "k", "default")],
                self._quit_with, focus=None)
            return
        self.exit(self.summary)

    def _quit_with(self, how: str) -> None:
        if how == "leave":
            self.exit(self.summary)
            return
        command = Command.LAND_ALL if how == "land" else Command.RTL_ALL
        self.send(Request(command), "land all and quit" if how == "land" else "RTL all and quit")
        if self.mission_running:
            self.quit_early = self._quit_when_done = True
            return

        async def exit_when_sent() -> None:
            idle = getattr(self.commands, "idle", None)
            if idle is not None:
                await idle()
            self.exit(self.summary)

        self.run_worker(exit_when_sent(), name="quit", exclusive=True)

    def get_system_commands(self, screen: Screen) -> Iterable[SystemCommand]:
        yield from super().get_system_commands(screen)
        table = [
            ("Pause", "Hold every vehicle where it is (p)", "pause"),
            ("Resume", "Go on with the stage (r)", "resume"),
            ("Skip stage", "End this stage, go to the next (n)", "skip"),
            ("Land all", "Hold, then land every vehicle (l)", "land_all"),
            ("RTL all", "Hold, then return every vehicle to launch (h)", "rtl_all"),
            ("Land selected", "Land the selected vehicles (L)", "land_selected"),
            ("RTL selected", "Return the selected vehicles to launch (H)", "rtl_selected"),
            ("Disarm selected", "On the ground; forced only with a confirmation (D)",
             "disarm_selected"),
        ]
        for title, help_text, action in table:
            if self._ACTION_COMMAND[action] in self.allowed:
                yield SystemCommand(title, help_text, getattr(self, f"action_{action}"))


class _Discard:
    """The runner's ``out`` while the TUI shows its progress instead."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


class FlySession:
    """A mission flown under the TUI: ``async with FlySession(runner) as s:`` starts the
    runner in its own task and builds ``s.app`` over it; run the app inside (``run_async``
    or, in tests, ``run_test``). On leaving, a mission still flying is interrupted (as
    Ctrl-C: ``on_interrupt``, or ``Command.INTERRUPT``) and waited for, with the runner's
    progress lines back on its ``out``; ``s.summary`` is then the runner's summary."""

    def __init__(self, runner: Any, *, on_interrupt: Callable[[], None] | None = None,
                 refresh_hz: float = 5.0) -> None:
        from .model import LiveSource

        self.runner = runner
        self.on_interrupt = on_interrupt
        self.source = LiveSource(runner.gcs, runner)
        self.after = LinkCommands(runner.gcs, on_event=self.source.feed.push_runner,
                                  clock=self.source.now)
        self.refresh_hz = refresh_hz
        self.summary: dict[str, Any] | None = None
        self._out = runner.out
        self.task: asyncio.Task[dict[str, Any]] | None = None
        self._after_task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> FlySession:
        self.runner.out = _Discard()
        self.task = asyncio.create_task(self.runner.run(), name="swarmgcs-runner")
        self._after_task = asyncio.create_task(self.after.run(), name="swarmgcs-tui-commands")
        self.app = SwarmApp(self.source, self.runner, runner_task=self.task,
                            after_commands=self.after, on_interrupt=self.on_interrupt,
                            refresh_hz=self.refresh_hz)
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self.task is not None and self._after_task is not None
        if not self.task.done():
            self.runner.out = self._out
            print("swarmgcs: the TUI closed while the mission flies: interrupting",
                  file=sys.stderr, flush=True)
            self.app.quit_early = True
            if self.on_interrupt is not None:
                self.on_interrupt()
            else:
                self.runner.request(Request(Command.INTERRUPT))
        try:
            self.summary = await self.task
        finally:
            self.runner.out = self._out
            self.after.close()
            await self._after_task


async def fly_with_tui(
    runner: Any,
    *,
    on_interrupt: Callable[[], None] | None = None,
    headless: bool = False,
    size: tuple[int, int] | None = None,
) -> tuple[dict[str, Any], bool]:
    """Fly ``runner``'s mission under the TUI (``swarmgcs fly --tui``). Returns (the
    runner's summary, whether the operator quit or interrupted the mission). Raises
    ValueError, before anything flies, when there is no terminal to draw on (unless
    Textual's driver is chosen with TEXTUAL_DRIVER, e.g. the headless one)."""
    if not headless and not os.environ.get("TEXTUAL_DRIVER") and not (
        sys.stdin.isatty() and sys.stdout.isatty()
    ):
        raise ValueError("--tui needs a terminal (stdin and stdout); nothing was armed")
    async with FlySession(runner, on_interrupt=on_interrupt) as session:
        await session.app.run_async(headless=headless, size=size)
    assert session.summary is not None
    return session.summary, session.app.quit_early
