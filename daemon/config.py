"""The daemon's settings: one pydantic-settings model from a TOML file and `LABVOLT_*` variables.

Precedence: explicit overrides (command-line flags) > environment > TOML file > defaults.
Nested values use `__` in the environment (`LABVOLT_SERIAL__BAUD=19200`).

Every hardware value that nobody has confirmed on a real controller (docs/protocol.md marks
them *assumed*) is a setting here with a comment saying so, never a constant in code. What
the controller is assumed to do is the driver's own ControllerAssumptions (the same object
the session and the fake robot take), embedded as `controller`; the arm's calibration,
geometry and joint limits are the arm model's own pydantic model, embedded as `arm`: neither
is repeated field by field.
"""

from __future__ import annotations

import contextvars
import difflib
import math
import os
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from daemon.wire.keys import ENDPOINT_ENV, default_endpoint
from drivers.labvolt5250.assumptions import ControllerAssumptions, renamed_key
from drivers.labvolt5250.driver import DriverSettings, ReplyTimeouts
from drivers.labvolt5250.link import LinkSettings
from drivers.labvolt5250.model import ArmModel
from planner.input_errors import first_problem
from planner.presets import Preset

if TYPE_CHECKING:
    from daemon.planning import RestartSettings
    from planner.timing import TimingLimits

BITS_PER_BYTE = 10  # 8N1: start bit + 8 data bits + stop bit
LINK_BUDGET_FRACTION = 0.9  # refuse a rate whose traffic exceeds 90 % of the link (docs/api.md)
ENV_PREFIX = "LABVOLT_"
# LABVOLT_* variables that are not settings: the endpoint the daemon and its clients share,
# and the file the TUI demo's test writes its last screen to
OTHER_VARIABLES = frozenset({ENDPOINT_ENV, "LABVOLT_DEMO_CAPTURE"})


class ConfigError(ValueError):
    """A setting is invalid; the message is one line naming the field."""


class _Section(BaseModel):
    """One `[section]` of the daemon's settings (the names say so: the driver, the planner and
    the emulator have Settings of their own)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_assignment=True)


class SerialSection(LinkSettings):
    """The controller's serial line: the driver's own LinkSettings, plus reply timeouts.

    8N1 at 9600 baud without flow control is *sure* (docs/protocol.md); the line ending
    (CR or CR LF, both accepted by the controller) is assumed to be free to choose.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    port: str | None = None  # type: ignore[assignment]  # device path; --port overrides it
    reply_timeout_s: float = Field(1.0, gt=0)
    # assumed: HARDHOME "takes up to ~30 s"; nobody measured the slowest arm.
    hardhome_timeout_s: float = Field(60.0, gt=0)

    def link(self, port: str | None = None) -> LinkSettings:
        """The driver's settings for `port` (or the configured one)."""
        device = port or self.port
        if not device:
            raise ConfigError("no serial port: give --port DEVICE or serial.port")
        fields = self.model_dump(include=set(LinkSettings.model_fields))
        return LinkSettings(**{**fields, "port": device})


class ZenohSection(_Section):
    """Where the daemon is reached (docs/api.md: peer mode on loopback, scouting off)."""

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=lambda: [default_endpoint()])  # $LABVOLT_ENDPOINT
    connect: list[str] = Field(default_factory=list)
    config_file: Path | None = None  # a standard Zenoh JSON5 file; its values win
    multicast_scouting: bool = False


class PlannerSection(_Section):
    """Planning defaults for `cmd/move`; the daemon always plans the whole arm."""

    preset: Preset = "default"
    margin_cm: float = Field(1.0, ge=0)  # clearance kept by every link from every obstacle
    # assumed joint limits of the time law (the controller's real profile is unknown).
    joint_speed_deg_s: float = Field(30.0, gt=0)
    joint_accel_deg_s2: float = Field(60.0, gt=0)
    tool_speed_cm_s: float = Field(7.5, gt=0)  # the paper's nominal tool speed
    # wall time one plan may take; a request that needs longer is refused `no_path`
    time_budget_s: float = Field(2.0, gt=0)
    # the `paper` preset's swarm takes seconds: its own budget (a request's deadline caps both)
    paper_time_budget_s: float = Field(30.0, gt=0)
    # plans run in a worker process; one that overruns its budget by this much is killed
    kill_grace_s: float = Field(0.5, gt=0)
    queue_size: int = Field(2, ge=0)  # cmd/plan requests waiting; beyond: `busy` at once
    # niceness of what-if plans (cmd/plan); a move's plan runs at control.process_nice, so on a
    # loaded machine the operator's move wins the CPU from queries
    worker_nice: int = Field(5, ge=-20, le=19)
    scene: Path | None = None  # a scene file (planner/scene.py): its obstacles
    # a worker that dies (at idle, mid-plan, while it starts) or cannot be started is started
    # again: at once the first time, then after restart_backoff_s, doubling up to
    # restart_backoff_max_s. More than max_restarts failures within restart_window_s and the
    # planner is down (a `planner` fault): plans and moves are refused `fault` at once, and a
    # new worker is tried every restart_backoff_max_s until one starts
    restart_backoff_s: float = Field(0.1, gt=0)
    restart_backoff_max_s: float = Field(5.0, gt=0)
    max_restarts: int = Field(5, ge=0)
    restart_window_s: float = Field(60.0, gt=0)
    spawn_timeout_s: float = Field(60.0, gt=0)  # a worker not ready this long has failed
    # a planner host's socket (`labvolt planner-host`): it forks the worker from numpy, scipy
    # and the planner loaded once for every daemon of the machine; unset, or where it cannot,
    # the daemon spawns its own worker
    host_socket: Path | None = None

    @model_validator(mode="after")
    def _backoff_order(self) -> PlannerSection:
        if self.restart_backoff_s > self.restart_backoff_max_s:
            raise ValueError("restart_backoff_s must not exceed restart_backoff_max_s")
        return self

    def restart_settings(self) -> RestartSettings:
        """How the planner restarts its worker (daemon/planning.py)."""
        from daemon.planning import RestartSettings

        return RestartSettings(
            backoff_s=self.restart_backoff_s,
            backoff_max_s=self.restart_backoff_max_s,
            max_restarts=self.max_restarts,
            window_s=self.restart_window_s,
            spawn_timeout_s=self.spawn_timeout_s,
        )

    def budget_s(self, preset: Preset) -> float:
        return self.paper_time_budget_s if preset == "paper" else self.time_budget_s

    def timing_limits(self) -> TimingLimits:
        """The planner's time law under these limits (the same for every joint)."""
        from planner.timing import TimingLimits

        return TimingLimits(
            joint_speed_deg_s=(self.joint_speed_deg_s,) * 4,
            joint_accel_deg_s2=(self.joint_accel_deg_s2,) * 4,
            tool_speed_cm_s=self.tool_speed_cm_s,
        )


class ControlSection(_Section):
    """The fixed-rate streaming loop and its safety tolerances."""

    rate_hz: float = Field(10.0, gt=0, le=1000)
    # at rest (homed or not, nothing held, moving, stopping or homing, every reading in,
    # and no request nor a moved reading for rest_after_s) the loop ticks at this rate:
    # a GET POS and a `state` each (at least twice a controller.watchdog_s); the first
    # request brings rate_hz back at once. Equal to rate_hz: the loop never slows
    rest_rate_hz: float = Field(2.0, gt=0, le=1000)
    rest_after_s: float = Field(2.0, ge=0)
    # a joint further than this from where it was commanded one tick earlier is a fault:
    # the arm is blocked (collision suspect) and must be homed again.
    following_error_deg: float = Field(4.0, gt=0)
    following_error_mm: float = Field(5.0, gt=0)  # the gripper's tolerance
    position_tolerance_deg: float = Field(0.05, gt=0)  # "arrived" at the end of a motion
    settle_timeout_s: float = Field(3.0, gt=0)  # after the last setpoint / a STOP
    max_missed_replies: int = Field(2, ge=1)  # consecutive silent ticks before link_down
    jog_max_deg: float = Field(10.0, gt=0)
    # a tick this many periods late while streaming is a controlled stop (`overrun` fault):
    # the arm has stood at its last setpoint that long, and the loop cannot be trusted
    max_late_periods: float = Field(1.0, gt=0)
    # a motion starts only if the arm is this close to the pose it was planned from ...
    start_tolerance_deg: float = Field(0.5, gt=0)
    # ... and its first RUN leaves within this long of the plan's acceptance
    start_timeout_s: float = Field(0.5, gt=0)
    # longest motion accepted (a tiny speed_scale could otherwise hold the arm for days)
    max_motion_s: float = Field(600.0, gt=0)
    # SCHED_FIFO priority of the control loop and the serial reader (needs CAP_SYS_NICE;
    # without it they run at normal priority); None: never ask
    realtime_priority: int | None = Field(20, ge=1, le=99)
    # longest a woken control loop waits for Python's GIL while another thread runs
    gil_switch_interval_s: float = Field(0.001, gt=0, le=0.1)
    # niceness of the daemon's other threads (Zenoh's, the event loop's): below 0 they win the
    # CPU from other programs (needs CAP_SYS_NICE); None: leave it
    process_nice: int | None = Field(-5, ge=-20, le=19)


class ApiSection(_Section):
    """Bounds on what clients can ask of the daemon: every queue and payload is bounded."""

    # the largest payload any key accepts (cmd/scene's obstacles included); larger ones are
    # refused before they are parsed
    max_payload_bytes: int = Field(65536, ge=1024)
    max_obstacles: int = Field(100, ge=1)
    # requests being served at once (planning ones included); beyond: `busy` at once
    max_in_flight: int = Field(32, ge=1)
    # a request's deadline: the client's timeout from its attachment, else this; capped
    default_timeout_s: float = Field(10.0, gt=0)
    max_timeout_s: float = Field(60.0, gt=0)
    # journal records waiting to be written before requests are refused `busy`
    journal_backlog: int = Field(2000, ge=10)


class DaemonConfig(BaseSettings):
    """Everything `labvolt daemon` can be told; see labvolt.toml for a commented example."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter="__",
        extra="forbid",
        validate_default=True,
        allow_inf_nan=False,
    )

    robot: str = Field("arm1", pattern=r"^[A-Za-z0-9_\-]+$")
    # None: this robot's own folder, <XDG_STATE_HOME or ~/.local/state>/labvolt/<robot>/
    # (never a file two daemons share)
    journal: Path | None = None
    log_file: Path | None = None  # JSON lines
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    serial: SerialSection = Field(default_factory=SerialSection)
    # what the daemon, its driver and the fake robot assume of the controller: one model
    controller: ControllerAssumptions = Field(default_factory=ControllerAssumptions)
    control: ControlSection = Field(default_factory=ControlSection)
    planner: PlannerSection = Field(default_factory=PlannerSection)
    zenoh: ZenohSection = Field(default_factory=ZenohSection)
    api: ApiSection = Field(default_factory=ApiSection)
    arm: ArmModel = Field(default_factory=ArmModel)

    @field_validator("journal", "log_file", mode="before")
    @classmethod
    def _expand(cls, v: Any) -> Any:
        return Path(v).expanduser() if isinstance(v, str) else v

    @model_validator(mode="after")
    def _fits_link(self) -> DaemonConfig:
        check_link_budget(self)
        return self

    @model_validator(mode="after")
    def _plans_the_controller_can_follow(self) -> DaemonConfig:
        # a time law faster than the controller moves would lag into a following error
        top = self.controller.max_joint_speed_deg_s
        if self.planner.joint_speed_deg_s > top:
            raise ValueError(
                f"planner.joint_speed_deg_s={self.planner.joint_speed_deg_s:g} exceeds "
                f"controller.max_joint_speed_deg_s={top:g}: the arm could not follow the plan"
            )
        return self

    @model_validator(mode="after")
    def _streams_to_the_controller(self) -> DaemonConfig:
        if self.controller.run_during_move == "refuse":
            raise ValueError(
                'controller.run_during_move="refuse": the daemon streams a RUN every tick while '
                "the arm moves, which such a controller would refuse; it cannot be driven"
            )
        return self

    @model_validator(mode="after")
    def _starts_motions_in_time(self) -> DaemonConfig:
        # a motion's first RUN leaves at the next tick: a period longer than the start
        # deadline would refuse a motion accepted just after a tick, every time
        limit = self.control.start_timeout_s
        if self.period_s > limit:
            raise ValueError(
                f"control.rate_hz={self.control.rate_hz:g} is too slow: a tick every "
                f"{self.period_s:g} s, longer than control.start_timeout_s={limit:g} within "
                f"which a motion's first RUN must leave; use at least {1 / limit:g} Hz"
            )
        return self

    @model_validator(mode="after")
    def _feeds_the_watchdog(self) -> DaemonConfig:
        dog = self.controller.watchdog_s
        if dog is not None and self.period_s > dog / 2:
            raise ValueError(
                f"control.rate_hz={self.control.rate_hz:g} (a command every "
                f"{self.period_s * 1e3:.0f} ms) does not feed controller.watchdog_s={dog:g}: "
                f"use at least {2 / dog:g} Hz"
            )
        return self

    @model_validator(mode="after")
    def _rests_slower(self) -> DaemonConfig:
        rest = self.control.rest_rate_hz
        if rest > self.control.rate_hz:
            raise ValueError(
                f"control.rest_rate_hz={rest:g} is faster than control.rate_hz="
                f"{self.control.rate_hz:g}: at rest the loop ticks slower, never faster"
            )
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        toml = _TOML_FILE.get()
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if toml is not None:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=toml))
        return tuple(sources)

    @property
    def period_s(self) -> float:
        return 1.0 / self.control.rate_hz

    @property
    def rest_period_s(self) -> float:
        """A tick's period at rest: the rest rate's, never longer than a configured watchdog
        allows (half its time, as for rate_hz)."""
        dog = self.controller.watchdog_s
        rest = 1.0 / self.control.rest_rate_hz
        return rest if dog is None else min(rest, dog / 2)

    @property
    def journal_path(self) -> Path:
        return self.journal or state_dir(self.robot) / "journal.jsonl"

    @property
    def points_path(self) -> Path:
        """The taught points, beside the journal (daemon/points.py)."""
        j = self.journal_path
        return j.with_name(f"{j.stem}.points.json")

    @property
    def log_path(self) -> Path:
        return self.log_file or state_dir(self.robot) / "daemon.log"

    def driver_settings(self) -> DriverSettings:
        """The driver's session settings: the same controller assumptions, and the timeouts
        and tolerances from the one place each is configured."""
        ser, con = self.serial, self.control
        return DriverSettings(
            controller=self.controller,
            timeouts=ReplyTimeouts(
                ack_s=ser.reply_timeout_s,
                position_s=ser.reply_timeout_s,
                hardhome_s=ser.hardhome_timeout_s,
            ),
            following_error_deg=con.following_error_deg,
            following_error_mm=con.following_error_mm,
        )


_TOML_FILE: contextvars.ContextVar[Path | None] = contextvars.ContextVar("toml", default=None)


def state_dir(robot: str) -> Path:
    """Where one robot's daemon keeps its journal and log (the XDG state directory)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "labvolt" / robot


def run_line_max_bytes(cfg: DaemonConfig) -> int:
    """Longest `RUN s 0 g wr wp el sh ba 0 1` line any allowed setpoint can produce."""
    ranges = cfg.arm.count_ranges()
    widths = [max(len(str(int(lo))), len(str(int(hi)))) for lo, hi in ranges]
    fixed = cfg.controller.run_fixed_fields
    fields = [len("RUN"), len(str(cfg.controller.max_speed_pct)), len(str(fixed[0])), *widths]
    fields += [len(str(fixed[1])), len(str(fixed[2]))]
    return sum(fields) + len(fields) - 1 + _eol_bytes(cfg)


def tick_tx_bytes(cfg: DaemonConfig) -> int:
    """Bytes the daemon sends per control tick: one RUN and one GET POS, worst case."""
    return run_line_max_bytes(cfg) + len("GET POS") + _eol_bytes(cfg)


def tick_rx_bytes(cfg: DaemonConfig) -> int:
    """Bytes the controller sends per tick, worst case: a `P` line plus an `>END`."""
    widths = [max(len(str(int(lo))), len(str(int(hi)))) for lo, hi in cfg.arm.count_ranges()]
    p_line = 1 + sum(w + 1 for w in widths) + 2 * 7 + 2  # two unknown ints, up to 6 digits
    return p_line + len(">END") + 2 + 2  # CR LF after each line


def link_utilization(cfg: DaemonConfig, rate_hz: float | None = None) -> tuple[float, float]:
    """Fraction of the link used (out, in) by the streaming traffic at `rate_hz`."""
    rate = cfg.control.rate_hz if rate_hz is None else rate_hz
    per_byte = BITS_PER_BYTE / cfg.serial.baud
    return tick_tx_bytes(cfg) * per_byte * rate, tick_rx_bytes(cfg) * per_byte * rate


def check_link_budget(cfg: DaemonConfig) -> None:
    """Refuse a control rate whose per-tick traffic would not fit 90 % of the serial link."""
    out, inn = link_utilization(cfg)
    worst = max(out, inn)
    if worst > LINK_BUDGET_FRACTION:
        tx = tick_tx_bytes(cfg)
        rx = tick_rx_bytes(cfg)
        ms_tx = tx * BITS_PER_BYTE / cfg.serial.baud * 1000
        period_ms = 1000.0 / cfg.control.rate_hz
        max_rate = LINK_BUDGET_FRACTION * cfg.serial.baud / (BITS_PER_BYTE * max(tx, rx))
        raise ValueError(
            f"control.rate_hz={cfg.control.rate_hz:g} does not fit the link: a tick sends {tx} "
            f"bytes ({ms_tx:.1f} ms at {cfg.serial.baud} baud) and receives up to {rx} bytes "
            f"in a {period_ms:.1f} ms period, {worst:.0%} of the link (limit "
            f"{LINK_BUDGET_FRACTION:.0%}); use at most {math.floor(max_rate * 10) / 10:g} Hz"
        )


def _eol_bytes(cfg: DaemonConfig) -> int:
    return 1 if cfg.serial.line_ending == "CR" else 2


def format_validation_error(err: ValidationError, model: type[BaseModel] | None = None) -> str:
    """One line naming the bad field and the value it was given, for start-up refusals; an
    unknown key of `model` (default: DaemonConfig) with the one it was probably meant to be."""
    problem = first_problem(err, model or DaemonConfig)
    loc, msg, value = problem.path, problem.message, problem.value
    if problem.kind == "extra_forbidden":
        msg = f"not a setting (did you mean {problem.guess}?)" if problem.guess else "not a setting"
    if loc and isinstance(value, (str, int, float)) and len(str(value)) <= 40:
        loc = f"{loc}={value:g}" if isinstance(value, float) else f"{loc}={value}"
    return (
        f"invalid setting {loc}: {msg}{problem.more}"
        if loc
        else f"invalid setting {msg}{problem.more}"
    )


def setting_variables() -> list[str]:
    """Every `LABVOLT_*` variable the settings read: each field, a section as a whole too."""
    names: list[str] = []

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, field in model.model_fields.items():
            names.append(prefix + name.upper())
            inner = field.annotation
            if isinstance(inner, type) and issubclass(inner, BaseModel):
                walk(inner, f"{prefix}{name.upper()}__")

    walk(DaemonConfig, ENV_PREFIX)
    return names


def check_environment(environ: Mapping[str, str] | None = None) -> None:
    """Refuse a `LABVOLT_*` variable that is no setting: pydantic-settings would ignore a
    misspelt one, and the daemon would run without it."""
    env = os.environ if environ is None else environ
    known = setting_variables()
    allowed = set(known) | OTHER_VARIABLES
    for var in sorted(env):
        upper = var.upper()  # pydantic-settings reads them case-insensitively
        if not upper.startswith(ENV_PREFIX) or upper in allowed:
            continue
        # compared without the prefix all of them share, which would make any name look close
        names = {v.removeprefix(ENV_PREFIX): v for v in [*known, *OTHER_VARIABLES]}
        guess = difflib.get_close_matches(upper.removeprefix(ENV_PREFIX), names, n=1, cutoff=0.6)
        hint = f"did you mean {names[guess[0]]}?" if guess else "labvolt.toml lists the settings"
        section, _, key = upper.removeprefix(ENV_PREFIX).partition("__")
        renamed = renamed_key(key.lower(), env[var]) if section == "CONTROLLER" else None
        if renamed is not None:
            hint = f"did you mean {ENV_PREFIX}CONTROLLER__{renamed.key.upper()}?"
        raise ConfigError(
            f"environment variable {var}={env[var]!r} is not a setting "
            f"({ENV_PREFIX}<NAME> or {ENV_PREFIX}<SECTION>__<NAME>; {hint})"
        )


def check_writable(path: Path, setting: str, *, make_parents: bool = True) -> None:
    """Refuse, before anything starts, a file that could not be written (the journal, the
    log, the fake robot's record): it must not be a directory, and its directory (created
    if `make_parents`, as the journal and the log do) must take a new file, or the file
    itself an append. Nothing is left behind but that directory."""
    where, parent = f"{setting}={path}", path.parent
    if path.is_dir():
        raise ConfigError(f"{where} is a directory: give a file (in it, say)")
    try:
        if make_parents:
            parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot create its directory {parent}: {_why(exc)}") from None
    if not parent.is_dir():
        raise ConfigError(f"{where}: its directory {parent} does not exist")
    try:
        if path.exists():
            with path.open("a+b"):
                pass
        else:
            with tempfile.TemporaryFile(dir=parent):
                pass
    except OSError as exc:
        if path.exists():
            raise ConfigError(f"{where} cannot be written: {_why(exc)}") from None
        raise ConfigError(f"{where}: no file can be made in {parent}: {_why(exc)}") from None


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def load_config(path: Path | str | None = None, /, **overrides: Any) -> DaemonConfig:
    """Read settings; any problem raises ConfigError with a one-line message."""
    toml: Path | None = None
    if path is not None:
        toml = Path(path).expanduser()
        if not toml.is_file():
            raise ConfigError(f"config file not found: {toml}")
        try:
            tomllib.loads(toml.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config file {toml} is not valid TOML: {exc}") from None
    check_environment()
    token = _TOML_FILE.set(toml)
    try:
        return DaemonConfig(**_nest(overrides))
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc)) from None
    finally:
        _TOML_FILE.reset(token)


def with_scene_table(cfg: DaemonConfig, table_z_cm: float, scene: Path) -> DaemonConfig:
    """The one table height: a scene file's `[table]` is the plane the daemon plans above
    and the fake robot it starts checks against. A config's `[arm] table_z_cm` that says
    otherwise is refused rather than one of them silently winning."""
    if "table_z_cm" in cfg.arm.model_fields_set and cfg.arm.table_z_cm != table_z_cm:
        raise ConfigError(
            f"the table is at z = {table_z_cm:g} cm in {scene} but at {cfg.arm.table_z_cm:g} cm "
            "in the config's [arm] table_z_cm: give it once"
        )
    arm = cfg.arm.model_copy(update={"table_z_cm": table_z_cm})
    return cfg.model_copy(update={"arm": arm})


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    """`{"control.rate_hz": 5}` -> `{"control": {"rate_hz": 5}}`; None values are dropped."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        if value is None:
            continue
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out
