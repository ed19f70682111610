"""Scenario configuration: YAML in, typed and validated immutable dataclasses out.

Units are SI inside. At the edge, keys carry their unit in their name
(``spacing_m``, ``bandwidth_hz``, ``tx_power_dbm``, ``noise_dbm_per_hz``);
dB quantities are converted once, here.

Every problem raises :class:`ConfigError`, whose message names the file, the
key path, what was expected and what was found, e.g.::

    configs/x.yaml: wireless.bandwidth_hz: expected a number > 0, found -2

Unknown keys and duplicate keys are rejected (a typo must not silently fall
back to a default). The paper's scenario is embedded in the package
(:func:`default_scenario_path`), and ``configs/paper-triangle.yaml`` is the
same file.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import yaml

from .control import FollowerGains, error_matrices, printed_error_matrices
from .formations import FIRST_FOLLOWER_ID, SHAPES, Link, Shape, directed_links, forward_deg, nearest_neighbours, \
    slot_offsets_m
from .graph_stability import formation_eigenvalues
from .reliability import LinkParams, dbm_to_w

__all__ = [
    "ConfigError",
    "Follower",
    "LeaderLeg",
    "Formation",
    "StabilityConfig",
    "WirelessConfig",
    "ReliabilityConfig",
    "InitialCondition",
    "SimulationConfig",
    "Scenario",
    "Endpoint",
    "VehiclesConfig",
    "BridgeConfig",
    "load_scenario",
    "load_scenario_text",
    "read_config_text",
    "default_scenario_path",
    "Node",
]


class ConfigError(ValueError):
    """A configuration problem: ``file: key.path: message``."""

    def __init__(self, source: str, path: str, message: str):
        self.source = source
        self.path = path
        self.message = message
        where = f"{path}: " if path else ""
        super().__init__(f"{source}: {where}{message}")


def _show(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    if isinstance(value, dict):
        text = "a mapping"
    elif isinstance(value, list):
        text = f"a list of {len(value)}" if len(value) > 4 else str(value)
    elif value is None:
        text = "nothing (null)"
    return text if len(text) <= 60 else text[:57] + "..."


class Node:
    """A cursor into the parsed YAML that knows its key path and its file.

    Typed getters consume keys; :meth:`done` rejects what was not consumed.
    Used by this module and by later config sections (vehicles, bridge, shim).
    """

    def __init__(self, value: Any, source: str, path: str = ""):
        self.value = value
        self.source = source
        self.path = path
        self._used: set[str] = set()

    # -- helpers ---------------------------------------------------------
    def error(self, message: str, key: str | None = None) -> ConfigError:
        return ConfigError(self.source, self._join(key) if key is not None else self.path, message)

    def _join(self, key: str | int) -> str:
        if isinstance(key, int):
            return f"{self.path}[{key}]"
        return f"{self.path}.{key}" if self.path else str(key)

    def _mapping(self) -> dict:
        if not isinstance(self.value, dict):
            raise ConfigError(self.source, self.path, f"expected a mapping, found {_show(self.value)}")
        return self.value

    def has(self, key: str) -> bool:
        return key in self._mapping()

    def child(self, key: str, default: Any = ...) -> "Node":
        m = self._mapping()
        self._used.add(key)
        if key not in m:
            if default is not ...:
                return Node(default, self.source, self._join(key))
            raise ConfigError(self.source, self._join(key), "required key is missing")
        return Node(m[key], self.source, self._join(key))

    def items(self) -> list["Node"]:
        if not isinstance(self.value, list):
            raise ConfigError(self.source, self.path, f"expected a list, found {_show(self.value)}")
        return [Node(v, self.source, self._join(i)) for i, v in enumerate(self.value)]

    def keys(self) -> list[str]:
        return [str(k) for k in self._mapping()]

    def done(self) -> None:
        """Reject keys that no getter consumed."""
        extra = [str(k) for k in self._mapping() if k not in self._used]
        if extra:
            known = ", ".join(sorted(self._used)) or "none"
            raise ConfigError(
                self.source, self._join(extra[0]), f"unknown key (known keys here: {known})"
            )

    # -- typed getters ---------------------------------------------------
    def as_float(
        self,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(self.source, self.path, f"expected a number{_bounds(gt, ge, lt, le)}, found {_show(v)}")
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(self.source, self.path, f"expected a finite number, found {v}")
        if (gt is not None and not v > gt) or (ge is not None and not v >= ge) or (
            lt is not None and not v < lt
        ) or (le is not None and not v <= le):
            raise ConfigError(self.source, self.path, f"expected a number{_bounds(gt, ge, lt, le)}, found {_show(self.value)}")
        return v

    def as_int(self, *, ge: int | None = None, le: int | None = None) -> int:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            else:
                raise ConfigError(self.source, self.path, f"expected an integer{_bounds(None, ge, None, le)}, found {_show(v)}")
        if (ge is not None and v < ge) or (le is not None and v > le):
            raise ConfigError(self.source, self.path, f"expected an integer{_bounds(None, ge, None, le)}, found {v}")
        return int(v)

    def as_str(self, choices: Iterable[str] | None = None) -> str:
        v = self.value
        if not isinstance(v, str):
            raise ConfigError(self.source, self.path, f"expected a string, found {_show(v)}")
        if choices is not None:
            choices = list(choices)
            if v not in choices:
                raise ConfigError(self.source, self.path, f"expected one of {', '.join(choices)}, found {v!r}")
        return v

    def as_bool(self) -> bool:
        if not isinstance(self.value, bool):
            raise ConfigError(self.source, self.path, f"expected true or false, found {_show(self.value)}")
        return self.value

    def as_vec(self, n: int, **bounds: float) -> tuple[float, ...]:
        v = self.value
        if not isinstance(v, list) or len(v) != n:
            raise ConfigError(self.source, self.path, f"expected a list of {n} numbers, found {_show(v)}")
        return tuple(Node(x, self.source, self._join(i)).as_float(**bounds) for i, x in enumerate(v))

    def get_float(self, key: str, default: Any = ..., **bounds: float) -> float:
        return self.child(key, default).as_float(**bounds)

    def get_int(self, key: str, default: Any = ..., **bounds: int) -> int:
        return self.child(key, default).as_int(**bounds)

    def get_str(self, key: str, default: Any = ..., choices: Iterable[str] | None = None) -> str:
        return self.child(key, default).as_str(choices)

    def get_bool(self, key: str, default: Any = ...) -> bool:
        return self.child(key, default).as_bool()


def _bounds(gt, ge, lt, le) -> str:
    parts = []
    if gt is not None:
        parts.append(f"> {gt:g}")
    if ge is not None:
        parts.append(f">= {ge:g}")
    if lt is not None:
        parts.append(f"< {lt:g}")
    if le is not None:
        parts.append(f"<= {le:g}")
    return (" " + " and ".join(parts)) if parts else ""


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys instead of keeping the last."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    loader.flatten_mapping(node)
    out: dict = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, f"unhashable key {key!r}", key_node.start_mark
            ) from None
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
# YAML 1.1 (PyYAML) reads ``20e6`` and ``1.0e-2`` as strings; YAML 1.2 and every
# user read them as numbers. Resolve floats the YAML 1.2 way.
_UniqueKeyLoader.yaml_implicit_resolvers = {
    k: [r for r in v if r[0] != "tag:yaml.org,2002:float"]
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def parse_yaml(text: str, source: str) -> Any:
    """Parse YAML safely; syntax errors become :class:`ConfigError` with line and column."""
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(source, "", f"invalid YAML: {where}{problem}") from None


# --------------------------------------------------------------------------- #
# Typed scenario
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class Follower:
    """One follower: its id, target offset behind the leader, gains per axis."""

    id: int
    offset_m: tuple[float, float]  # (x̄_{1,i}, ȳ_{1,i}) = leader minus follower
    gains_x: FollowerGains
    gains_y: FollowerGains
    neighbours: tuple[int, ...]  # ids of the followers it listens to


@dataclass(frozen=True)
class LeaderLeg:
    """The leader flies ``velocity_m_s`` for ``duration_s`` (from the formation's t = 0)."""

    velocity_m_s: tuple[float, float]
    duration_s: float


@dataclass(frozen=True)
class Formation:
    """The leader's motion and the followers' slots, gains and neighbours.

    ``shape`` is set when the config gave the formation by shape (the followers
    were then built by :mod:`mavswarm.formations`); ``None`` for explicit slots.
    """

    leader_velocity_m_s: tuple[float, float]
    altitude_m: float
    followers: tuple[Follower, ...]
    leader_legs: tuple[LeaderLeg, ...] = ()
    shape: Shape | None = None

    def leader_velocity_at(self, t_s: float) -> tuple[float, float]:
        """The leader's target velocity ``t_s`` after the formation engaged.

        ``leader_velocity_m_s`` before t = 0 (run-up) and when no legs are given;
        after the last leg the leader keeps its velocity.
        """
        if t_s < 0 or not self.leader_legs:
            return self.leader_velocity_m_s
        acc = 0.0
        for leg in self.leader_legs:
            acc += leg.duration_s
            if t_s < acc:
                return leg.velocity_m_s
        return self.leader_legs[-1].velocity_m_s

    @property
    def follower_ids(self) -> tuple[int, ...]:
        return tuple(f.id for f in self.followers)

    def neighbour_indices(self) -> list[list[int]]:
        index = {f.id: i for i, f in enumerate(self.followers)}
        return [[index[j] for j in f.neighbours] for f in self.followers]

    def pair_target_m(self, j: int, i: int) -> tuple[float, float]:
        """x̄_{j,i}, ȳ_{j,i} between followers j and i (x_j − x_i at target), by id."""
        by_id = {f.id: f for f in self.followers}
        oj, oi = by_id[j].offset_m, by_id[i].offset_m
        return (oi[0] - oj[0], oi[1] - oj[1])

    def links(self) -> tuple[Link, ...]:
        """Every directed link a follower listens to (the leader's, then each neighbour's), at its target
        slot-to-slot distance, follower by follower."""
        return directed_links(np.array([f.offset_m for f in self.followers], float).reshape(-1, 2),
                              self.neighbour_indices(), self.follower_ids)

    def follower_spacing_m(self) -> float:
        """Target distance between the first two followers (the link of Lemma 1)."""
        if len(self.followers) < 2:
            return float("nan")
        dx, dy = self.pair_target_m(self.followers[0].id, self.followers[1].id)
        return math.hypot(dx, dy)


@dataclass(frozen=True)
class StabilityConfig:
    k: float
    delay_requirement_s: float


@dataclass(frozen=True)
class WirelessConfig:
    link: LinkParams
    interferer_densities_per_m2: tuple[float, ...]


@dataclass(frozen=True)
class ReliabilityConfig:
    target: float
    spacings_m: tuple[float, ...]


@dataclass(frozen=True)
class InitialCondition:
    follower_id: int
    spacing_error_m: tuple[float, float]
    velocity_error_m_s: tuple[float, float]


@dataclass(frozen=True)
class SimulationConfig:
    duration_s: float
    initial_conditions: tuple[InitialCondition, ...]


@dataclass(frozen=True)
class Endpoint:
    """One vehicle endpoint: a pymavlink connection string and its system id."""

    role: str  # "leader" or "follower<id>"
    connection: str
    system_id: int | None  # None: take the first heartbeat's


@dataclass(frozen=True)
class VehiclesConfig:
    dialect: str  # auto | ardupilot | px4
    leader: Endpoint
    followers: tuple[Endpoint, ...]  # in the order of formation.followers
    heartbeat_timeout_s: float
    ready_timeout_s: float
    signing_key_file: Path | None = None  # MAVLink 2 signing: key from a file (relative to the config) ...
    signing_key_env: str | None = None  # ... or from this environment variable; never on the command line


@dataclass(frozen=True)
class BridgeConfig:
    """How the bridge flies (see docs/bridge.md)."""

    rate_hz: float = 20.0
    telemetry_rate_hz: float | None = None  # GLOBAL_POSITION_INT rate; None: twice rate_hz (at least 10 Hz)
    monitor_rate_hz: float = 1.0  # GPS_RAW_INT, SYS_STATUS, EXTENDED_SYS_STATE, EKF_STATUS_REPORT once airborne
    velocity_time_constant_s: float = 0.6
    speed_max_m_s: float = 10.0
    accel_max_m_s2: float = 1.6
    altitude_gain_1_s: float = 1.0
    min_separation_m: float = 1.0
    lost_link_timeout_s: float = 1.0
    lost_link_abort_s: float = 5.0
    lost_link_action: str = "hold"  # hold (then resume) | abort
    stale_info_s: float = 1.0  # a follower whose neighbour/leader information is older holds its velocity
    position_jump_m: float = 1.0  # a position step this much beyond what the velocity explains is a jump
    position_jump_confirm_s: float = 2.0  # users of a jumped position hold this long before the decision
    on_position_jump: str = "abort"  # abort | accept (after the confirmation window)
    on_reboot: str = "abort"  # abort | rejoin (a rebooted follower is flown back; the others hold)
    rejoin_timeout_s: float = 120.0  # a rejoin not done by then aborts the run
    geofence_radius_m: float = 1000.0
    on_exit: str = "hold"  # hold | land
    runup_s: float = 20.0
    runup_gain_1_s: float = 0.8
    runup_ic_s: float | None = None  # the initial errors come in over the run-up's last ... s (None: from their size)
    velocity_gain: float = 1.0  # fraction of a set-point change the vehicle's fast loop realises (identified)
    velocity_gain_tau_s: float = 7.0  # ... before its own slow integrator realises the rest (bridge/setpoint.py)
    shortfall_gain_1_s: float = 0.5  # set-point bias integrator against a tracking shortfall (0: off; bridge/setpoint.py)
    shortfall_max_m_s: float = 2.0  # ... and its largest bias
    altitude_hold: str = "bridge"  # bridge (climb-rate set-points) | autopilot (PX4: a z position set-point)
    formation_layer_m: float = 0.0  # follower i (0-based) flies the formation this much higher per index
    velocity_base_s: float = 0.0  # the set-point's base velocity follows the measured one over ... s (0: is it)
    leader_velocity_gain: float = 0.0  # the leader's set-point adds ... x (v̄ - its velocity) (0: v̄ alone)
    velocity_fusion_s: float = 0.0  # velocities follow each vehicle's position track slower than ... s (0: as reported)
    drift_feedforward: float = 0.0  # set-points subtract ... x (fused - reported velocity): the drift it flies
    settle_floor_k: float = 0.0  # each settle tolerance >= k x the noise floor of the leader's wobble (0: nominal)
    settle_floor_m_s: float = 0.0  # ... that floor identified for the airframe, m/s (0: measured in the run-up)
    settle_window_s: float = 1.0  # the settle rule judges each error's mean over this window (0: the raw errors)
    origin: tuple[float, float, float] | None = None  # None: the leader's first fix
    gcs: str | None = None  # ground-station connection string the swarm's traffic is forwarded to (mavswarm.gcs)
    view: str | None = None  # [HOST:]PORT of the live view (mavswarm.view)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Build it with :func:`load_scenario`."""

    name: str
    description: str
    formation: Formation
    stability: StabilityConfig
    wireless: WirelessConfig
    reliability: ReliabilityConfig
    simulation: SimulationConfig
    vehicles: VehiclesConfig | None = None
    bridge: BridgeConfig = field(default_factory=BridgeConfig)
    raw_sections: dict = field(default_factory=dict, compare=False)
    source: str = field(default="<memory>", compare=False)
    shim: Any = field(default=None, compare=False)  # a ShimSection (or mavswarm.shim.ShimConfig) when given
    #: per follower (same order), the identified velocity response; None when no vehicle_model: section
    vehicle_model: tuple | None = None

    def axis_matrices(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """M1, M2 (eq. 9) per axis."""
        nb = self.formation.neighbour_indices()
        fs = self.formation.followers
        return {
            "x": error_matrices([f.gains_x for f in fs], nb),
            "y": error_matrices([f.gains_y for f in fs], nb),
        }

    def printed_axis_matrices(self) -> dict[str, tuple[np.ndarray, np.ndarray]] | None:
        """M1 as printed in the paper, per axis (two followers only)."""
        fs = self.formation.followers
        if len(fs) != 2:
            return None
        return {
            "x": printed_error_matrices([f.gains_x for f in fs]),
            "y": printed_error_matrices([f.gains_y for f in fs]),
        }

    def initial_error_state(self, axis: str) -> np.ndarray:
        """e(0) = [δ_1,i ..., z_i ...] on ``axis`` from the initial conditions (zeros if absent)."""
        ax = {"x": 0, "y": 1}[axis]
        fs = self.formation.followers
        n = len(fs)
        e = np.zeros(2 * n)
        ic = {c.follower_id: c for c in self.simulation.initial_conditions}
        for i, f in enumerate(fs):
            if f.id in ic:
                e[i] = ic[f.id].spacing_error_m[ax]
                e[n + i] = ic[f.id].velocity_error_m_s[ax]
        return e


def _gains(node: Node) -> tuple[FollowerGains, FollowerGains]:
    def one(n: Node) -> FollowerGains:
        g = FollowerGains(
            a=n.get_float("a", gt=0.0),
            b=n.get_float("b", gt=0.0),
            a_hat=n.get_float("a_hat", gt=0.0),
            b_hat=n.get_float("b_hat", gt=0.0),
        )
        n.done()
        return g

    if isinstance(node.value, dict) and ("x" in node.value or "y" in node.value):
        gx, gy = one(node.child("x")), one(node.child("y"))
        node.done()
        return gx, gy
    g = one(node)
    return g, g


def _pair_key(node: Node, key: str) -> tuple[int, int]:
    parts = str(key).replace("-", ",").split(",")
    try:
        j, i = (int(p.strip()) for p in parts)
    except ValueError:
        raise node.error(f"expected a key of the form 'j,i' (two follower ids), found {key!r}", key) from None
    return j, i


# --------------------------------------------------------------------------- #
# The shim: section (validated here, with the rest; mavswarm.shim builds its delay model from it)
# --------------------------------------------------------------------------- #

SHIM_MODES = ("model", "constant", "uniform", "trace")
SHIM_POLICIES = ("deliver_late", "drop_late", "drop_below_sinr_floor")
SHIM_OVERTAKEN = ("drop", "hold")  # preserve_order: an overtaken message is dropped (superseded) or holds the newer


@dataclass(frozen=True)
class ShimSection:
    """A validated ``shim:`` section (SI units), plain data: :func:`mavswarm.shim.shim_config` makes the
    delay lines' :class:`~mavswarm.shim.ShimConfig` (with its delay model) from it.

    ``redraw`` is ``"per_packet"`` or ``"coherence_time"`` (then ``coherence_time_s`` is set).
    ``trace_csv`` is resolved relative to the config file (checked to exist here; its rows are read
    when the delay model is built). ``distance_m`` is the fixed distance the proxy uses until it has
    seen positions on both sides (default: the scenario's follower spacing).
    """

    mode: str
    tau_max_s: float
    density_per_m2: float
    redraw: str
    coherence_time_s: float | None
    policy: str
    sinr_floor_db: float | None
    preserve_order: bool
    seed: int | None
    constant_delay_s: float | None
    uniform_max_s: float | None
    trace_csv: Path | None
    distance_m: float
    link: LinkParams
    overtaken: str = "drop"  # with preserve_order: "drop" the overtaken (superseded) message, or "hold" the newer


def parse_shim_section(node: Node, scenario: "Scenario", base_dir: str | Path | None = None) -> ShimSection:
    """Validate a ``shim:`` section.

    Parameters
    ----------
    node : Node
        The section (its value may be ``None`` or ``{}`` for all defaults).
    scenario : Scenario
        Supplies the link parameters and defaults: ``tau_max_s`` = the delay
        requirement, ``density_per_m2`` = the first interferer density,
        ``uniform_max_s`` = ``tau_max_s``, ``distance_m`` = the follower spacing.
    base_dir : path, optional
        Directory ``trace_csv`` is relative to (default: the directory of ``node.source``).

    Raises
    ------
    ConfigError
        Naming the file and the key path, e.g. ``m.yaml: shim.policy: expected one of ...``.
    """
    if node.value is None:
        node = Node({}, node.source, node.path)
    node._mapping()  # type check with a clear message
    mode = node.get_str("mode", "model", choices=SHIM_MODES)
    tau_max = node.get_float("tau_max_s", scenario.stability.delay_requirement_s, gt=0.0, le=60.0)
    dens = node.get_float("density_per_m2", scenario.wireless.interferer_densities_per_m2[0], ge=0.0, le=100.0)
    redraw = node.get_str("redraw", "per_packet", choices=("per_packet", "coherence_time"))
    ct_node = node.child("coherence_time_s", None)
    ct = None if ct_node.value is None else ct_node.as_float(gt=0.0, le=3600.0)
    if redraw == "coherence_time" and ct is None:
        raise node.error("redraw: coherence_time needs coherence_time_s", "coherence_time_s")
    if redraw == "per_packet" and ct is not None:
        raise node.error("coherence_time_s is only used with redraw: coherence_time", "coherence_time_s")
    policy = node.get_str("policy", "deliver_late", choices=SHIM_POLICIES)
    fl_node = node.child("sinr_floor_db", None)
    floor = None if fl_node.value is None else fl_node.as_float(ge=-100.0, le=100.0)
    if policy == "drop_below_sinr_floor":
        if floor is None:
            raise node.error("policy drop_below_sinr_floor needs sinr_floor_db", "sinr_floor_db")
        if mode != "model":
            raise node.error(f"policy drop_below_sinr_floor needs mode: model (mode {mode} has no SINR)", "policy")
    elif floor is not None:
        raise node.error("sinr_floor_db is only used with policy: drop_below_sinr_floor", "sinr_floor_db")
    preserve = node.get_bool("preserve_order", True)
    over_node = node.child("overtaken", None)
    overtaken = "drop" if over_node.value is None else node.get_str("overtaken", "drop", choices=SHIM_OVERTAKEN)
    if over_node.value is not None and not preserve:
        raise node.error("overtaken is only used with preserve_order: true", "overtaken")
    seed_node = node.child("seed", None)
    seed = None if seed_node.value is None else seed_node.as_int(ge=0)
    const_node = node.child("constant_delay_s", None)
    const = None if const_node.value is None else const_node.as_float(ge=0.0, le=60.0)
    uni_node = node.child("uniform_max_s", None)
    uni = None if uni_node.value is None else uni_node.as_float(gt=0.0, le=60.0)
    tr_node = node.child("trace_csv", None)
    trace_path = None
    if tr_node.value is not None:
        base = Path(base_dir) if base_dir is not None else Path(node.source).parent
        trace_path = base / tr_node.as_str()
    spacing = scenario.formation.follower_spacing_m()
    dist = node.get_float("distance_m", spacing if spacing > 0 else 1.0, gt=0.0, le=1e6)
    node.done()

    if mode == "constant" and const is None:
        raise node.error("mode constant needs constant_delay_s", "constant_delay_s")
    if mode == "trace" and trace_path is None:
        raise node.error("mode trace needs trace_csv", "trace_csv")
    for key, val, want in (("constant_delay_s", const, "constant"), ("uniform_max_s", uni, "uniform"),
                           ("trace_csv", trace_path, "trace")):
        if val is not None and mode != want:
            raise node.error(f"{key} is only used with mode: {want} (mode is {mode})", key)
    if mode == "uniform" and uni is None:
        uni = tau_max
    if mode == "trace" and not trace_path.is_file():
        raise node.error(f"no such file {trace_path}", "trace_csv")
    return ShimSection(mode, tau_max, dens, redraw, ct, policy, floor, preserve, seed, const, uni,
                       trace_path, dist, scenario.wireless.link, overtaken)


def _explicit_followers(fm: Node) -> list[Follower]:
    """``formation.followers``: every follower's id, offset, gains and (optional) neighbours, by hand."""
    fnodes = fm.child("followers").items()
    if len(fnodes) < 2:
        raise fm.error(f"expected a list of at least 2 followers, found {len(fnodes)}", "followers")
    raw = []
    seen: set[int] = set()
    for fn in fnodes:
        fid = fn.get_int("id", ge=2, le=255)
        if fid in seen:
            raise fn.error(f"duplicate follower id {fid}", "id")
        seen.add(fid)
        offset = fn.child("offset_m").as_vec(2)
        gx, gy = _gains(fn.child("gains"))
        nb_node = fn.child("neighbours", None)
        nb = None if nb_node.value is None else tuple(x.as_int() for x in nb_node.items())
        fn.done()
        raw.append((fid, offset, gx, gy, nb, nb_node))
    ids = [r[0] for r in raw]
    followers = []
    for fid, offset, gx, gy, nb, nb_node in raw:
        if nb is None:
            nb = tuple(j for j in ids if j != fid)
        for j in nb:
            if j not in ids or j == fid:
                raise nb_node.error(f"expected ids of other followers ({', '.join(map(str, ids))}), found {j}")
        if not nb:
            raise nb_node.error("expected at least one neighbour")
        followers.append(Follower(fid, (offset[0], offset[1]), gx, gy, tuple(nb)))
    return followers


#: the keys of a formation given by shape (``followers:`` is the alternative)
SHAPE_KEYS = ("shape", "count", "spacing_m", "heading_deg", "gains", "nearest_neighbours", "neighbours")
#: the keys of a formation given by explicit slots (``shape:`` is the alternative)
EXPLICIT_KEYS = ("followers", "pair_targets_m")


def _shape_followers(fm: Node, leader_v: tuple[float, ...]) -> tuple[list[Follower], Shape]:
    """``formation: {shape, count, spacing_m, heading_deg, gains, nearest_neighbours, neighbours}``.

    Slots from :func:`mavswarm.formations.slot_offsets_m`; followers are ids 2 .. count in the shape's
    slot order; each follower's neighbours are its ``nearest_neighbours`` (default 1) nearest other
    followers, ties to the lower id (:func:`mavswarm.formations.nearest_neighbours`), unless
    ``neighbours: {id: [ids]}`` gives them for that follower.
    """
    if fm.has("shape") and fm.has("followers"):
        raise fm.error("give either shape (with count and spacing_m) or explicit followers, not both", "shape")
    if not fm.has("shape"):
        raise fm.error("required key is missing: give followers (explicit slots) or shape "
                       f"({', '.join(SHAPES)}) with count and spacing_m", "followers")
    name = fm.get_str("shape", choices=SHAPES)
    count_node = fm.child("count")
    v = count_node.value
    if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or not 3 <= v <= 255:
        raise count_node.error("expected an integer from 3 to 255 (vehicles with the leader: at least 2 "
                               f"followers, as for explicit followers), found {_show(v)}")
    count = int(v)
    spacing = fm.get_float("spacing_m", gt=0.0, le=1e5)
    heading = fm.get_float("heading_deg", 0.0, ge=-360.0, le=360.0)
    nearest = fm.get_int("nearest_neighbours", 1, ge=1)
    if nearest > count - 2:
        raise fm.error(f"expected an integer from 1 to {count - 2} (the other followers), found {nearest}",
                       "nearest_neighbours")
    gx, gy = _gains(fm.child("gains"))
    fwd = forward_deg(leader_v, heading)
    offsets = slot_offsets_m(name, count, spacing, fwd)
    ids = list(range(FIRST_FOLLOWER_ID, FIRST_FOLLOWER_ID + count - 1))
    derived = nearest_neighbours(offsets, nearest)
    nbs = {fid: tuple(ids[j] for j in row) for fid, row in zip(ids, derived)}
    given = fm.child("neighbours", None)
    if given.value is not None:
        for key, value in given._mapping().items():
            try:
                fid = int(key)
            except (TypeError, ValueError):
                fid = None
            if isinstance(key, bool) or fid not in nbs:
                raise given.error(f"expected a follower id from {ids[0]} to {ids[-1]}, found {key!r}", str(key))
            row = Node(value, given.source, given._join(str(key)))
            nb = tuple(x.as_int() for x in row.items())
            for j in nb:
                if j not in nbs or j == fid:
                    raise row.error(f"expected ids of other followers ({ids[0]} to {ids[-1]}), found {j}")
            if not nb or len(set(nb)) != len(nb):
                raise row.error(f"expected at least one neighbour, each once, found {list(nb)}")
            nbs[fid] = nb
    followers = [Follower(fid, (float(o[0]), float(o[1])), gx, gy, nbs[fid]) for fid, o in zip(ids, offsets)]
    return followers, Shape(name, count, spacing, heading, fwd, nearest)


def _build(root: Node, allow_unstable: bool = False) -> Scenario:
    name = root.get_str("name", "scenario")
    description = root.get_str("description", "")

    fm = root.child("formation")
    leader_v = fm.child("leader_velocity_m_s").as_vec(2)
    altitude = fm.get_float("altitude_m", 10.0, gt=0.0)
    if fm.has("shape") or not fm.has("followers"):
        followers, shape = _shape_followers(fm, leader_v)
    else:
        followers, shape = _explicit_followers(fm), None
        extra = [k for k in SHAPE_KEYS if fm.has(k)]
        if extra:
            raise fm.error(f"{extra[0]} is only used with shape: (these followers are given explicitly)", extra[0])
    ids = [f.id for f in followers]
    legs = []
    for ln in fm.child("leader_legs", []).items():
        vel = ln.child("velocity_m_s").as_vec(2)
        legs.append(LeaderLeg((vel[0], vel[1]), ln.get_float("duration_s", gt=0.0)))
        ln.done()
    formation = Formation((leader_v[0], leader_v[1]), altitude, tuple(followers), tuple(legs), shape)

    # Follower-to-follower targets, if given, must agree with the leader offsets.
    pt = fm.child("pair_targets_m", None)
    if pt.value is not None:
        for key in pt.keys():
            j, i = _pair_key(pt, key)
            if j not in ids or i not in ids or i == j:
                raise pt.error(f"expected two different follower ids from {ids}, found {key!r}", key)
            given = pt.child(key).as_vec(2)
            want = formation.pair_target_m(j, i)
            if any(abs(g - w) > 1e-9 * max(1.0, abs(w)) for g, w in zip(given, want)):
                raise pt.error(
                    f"inconsistent with the leader offsets: x̄{j}{i} = x̄1{i} − x̄1{j} and "
                    f"ȳ{j}{i} = ȳ1{i} − ȳ1{j} give [{want[0]:g}, {want[1]:g}], found [{given[0]:g}, {given[1]:g}]",
                    key,
                )
        pt.done()
    fm.done()

    st = root.child("stability")
    stability = StabilityConfig(
        k=st.get_float("k", gt=1.0),
        delay_requirement_s=st.get_float("delay_requirement_s", gt=0.0, le=10.0),
    )
    st.done()

    wl = root.child("wireless")
    link = LinkParams(
        nakagami_m=wl.get_int("nakagami_m", ge=1, le=50),
        path_loss_exponent=wl.get_float("path_loss_exponent", gt=2.0, le=8.0),
        tx_power_w=float(dbm_to_w(wl.get_float("tx_power_dbm", ge=-100.0, le=60.0))),
        noise_w_per_hz=float(dbm_to_w(wl.get_float("noise_dbm_per_hz", ge=-250.0, le=0.0))),
        bandwidth_hz=wl.get_float("bandwidth_hz", gt=0.0),
        packet_size_bits=wl.get_float("packet_size_bits", gt=0.0),
    )
    dens_node = wl.child("interferer_densities_per_m2")
    dens = tuple(d.as_float(ge=0.0, le=100.0) for d in dens_node.items())
    if not dens:
        raise dens_node.error("expected at least one density")
    wl.done()
    wireless = WirelessConfig(link, dens)

    rl = root.child("reliability", {})
    rel = ReliabilityConfig(
        target=rl.get_float("target", 0.9, gt=0.0, lt=1.0),
        spacings_m=tuple(x.as_float(gt=0.0) for x in rl.child("spacings_m", []).items()),
    )
    rl.done()

    sm = root.child("simulation", {})
    ics = []
    for cn in sm.child("initial_conditions", []).items():
        fid = cn.get_int("id")
        if fid not in ids:
            raise cn.error(f"expected a follower id from {ids}, found {fid}", "id")
        ics.append(
            InitialCondition(
                fid,
                tuple(cn.child("spacing_error_m", [0.0, 0.0]).as_vec(2)),
                tuple(cn.child("velocity_error_m_s", [0.0, 0.0]).as_vec(2)),
            )
        )
        cn.done()
    simulation = SimulationConfig(sm.get_float("duration_s", 30.0, gt=0.0, le=86400.0), tuple(ics))
    sm.done()

    vehicles = _vehicles(root.child("vehicles", None), formation)
    bridge = _bridge(root.child("bridge", {}))
    vmodel = _vehicle_model(root.child("vehicle_model", None), ids)
    # Sections parsed once the scenario exists (they take defaults from it); plan: is the plan module's.
    raw = {k: root.child(k).value for k in ("shim", "plan", "sweep", "identify") if root.has(k)}
    root.done()

    scenario = Scenario(name, description, formation, stability, wireless, rel, simulation,
                        vehicles, bridge, raw, root.source, vehicle_model=vmodel)
    if "shim" in raw:
        shim = parse_shim_section(Node(raw["shim"], root.source, "shim"), scenario)
        scenario = dataclasses.replace(scenario, shim=shim)
    for axis, (m1, m2) in scenario.axis_matrices().items():
        if allow_unstable:
            break
        ev = formation_eigenvalues(m1, m2)  # by the graph's blocks for a large formation
        worst = ev[np.argmax(ev.real)]
        if not worst.real < 0:
            raise fm.error(
                f"the gains give an unstable formation even without delay: M1 + M2 on axis {axis} "
                f"has eigenvalue {worst.real:.4g}{worst.imag:+.4g}j (expected all real parts < 0)",
                "followers",
            )
    return scenario


_VM_KEYS = {  # key: (bounds); accel_max_m_s2 may be null (no limit)
    "lag_s": dict(gt=0.0, le=60.0),
    "delay_s": dict(ge=0.0, le=5.0),
    "gain": dict(gt=0.0, le=5.0),
    "accel_max_m_s2": dict(gt=0.0, le=100.0),
    "slow_fraction": dict(ge=0.0, lt=1.0),
    "slow_lag_s": dict(gt=0.0, le=600.0),
    "noise_m_s": dict(ge=0.0, le=10.0),
}


def _vm_fields(node: Node, base: dict) -> dict:
    out = dict(base)
    for key, bounds in _VM_KEYS.items():
        if not node.has(key):
            continue
        c = node.child(key)
        out[key] = math.inf if key == "accel_max_m_s2" and c.value is None else c.as_float(**bounds)
    return out


def _vehicle_model(node: Node, ids: list[int]) -> tuple | None:
    """``vehicle_model:`` — the followers' identified velocity response (what ``mavswarm identify`` writes).

    The keys of :class:`mavswarm.vehicle_model.VehicleModel` (``lag_s`` required),
    for every follower, with optional per-follower overrides under
    ``followers: {<id>: {...}}``. Unknown keys are errors; ``source`` and
    ``fit`` (what identify records about the fit) are accepted and ignored.
    """
    if node.value is None:
        return None
    from .vehicle_model import VehicleModel

    node.child("lag_s")  # required
    base = _vm_fields(node, {})
    for k in ("source", "fit"):
        node.child(k, None)
    per = node.child("followers", {})
    over: dict[int, tuple[dict, Node]] = {}
    for key, value in per._mapping().items():
        try:
            fid = int(key)
        except (TypeError, ValueError):
            raise per.error(f"expected a follower id from {ids}, found {key!r}", str(key)) from None
        if fid not in ids:
            raise per.error(f"expected a follower id from {ids}, found {fid}", str(key))
        fn = Node(value, per.source, per._join(str(key)))
        fn._mapping()
        over[fid] = (_vm_fields(fn, base), fn)
        for k in _VM_KEYS:
            fn.child(k, None)
        fn.done()
    node.done()
    models = []
    for fid in ids:
        kw, where = over.get(fid, (base, node))
        try:
            models.append(VehicleModel(**kw))
        except ValueError as exc:
            raise where.error(str(exc)) from None
    return tuple(models)


def _endpoint(node: Node, role: str) -> Endpoint:
    conn = node.get_str("connection")
    if not conn.strip():
        raise node.error("expected a pymavlink connection string, found an empty string", "connection")
    sid_node = node.child("system_id", None)
    sid = None if sid_node.value is None else sid_node.as_int(ge=1, le=255)
    node.done()
    return Endpoint(role, conn, sid)


def _vehicles(node: Node, formation: Formation) -> VehiclesConfig | None:
    if node.value is None:
        return None
    dialect = node.get_str("dialect", "auto", choices=("auto", "ardupilot", "px4"))
    leader = _endpoint(node.child("leader"), "leader")
    fnodes = node.child("followers").items()
    ids = formation.follower_ids
    by_id = {}
    for fn in fnodes:
        fid = fn.get_int("id")
        if fid not in ids:
            raise fn.error(f"expected a follower id from {list(ids)}, found {fid}", "id")
        if fid in by_id:
            raise fn.error(f"duplicate follower id {fid}", "id")
        conn_node = Node({k: v for k, v in fn.value.items() if k != "id"}, fn.source, fn.path)
        fn.child("connection", None)
        fn.child("system_id", None)
        fn.done()
        by_id[fid] = _endpoint(conn_node, f"follower{fid}")
    missing = [i for i in ids if i not in by_id]
    if missing:
        raise node.error(f"no endpoint for follower(s) {missing}", "followers")
    eps = [leader] + [by_id[i] for i in ids]
    conns = [e.connection for e in eps]
    for i, c in enumerate(conns):
        if c in conns[:i]:
            raise node.error(f"two vehicles share the endpoint {c!r}", "followers")
    sids = [e.system_id for e in eps if e.system_id is not None]
    if len(set(sids)) != len(sids):
        raise node.error(f"system ids must differ, found {sids}", "followers")
    key_file = node.child("signing_key_file", None)
    key_env = node.child("signing_key_env", None)
    if key_file.value is not None and key_env.value is not None:
        raise node.error("give signing_key_file or signing_key_env, not both", "signing_key_env")
    kf = None
    if key_file.value is not None:
        kf = Path(node.source).parent / key_file.as_str()  # relative to the config; only ever read
    ke = None if key_env.value is None else key_env.as_str()
    if ke is not None and not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", ke):
        raise key_env.error(f"expected an environment variable name, found {ke!r}")
    out = VehiclesConfig(
        dialect,
        leader,
        tuple(by_id[i] for i in ids),
        node.get_float("heartbeat_timeout_s", 10.0, gt=0.0),
        node.get_float("ready_timeout_s", 90.0, gt=0.0),
        kf,
        ke,
    )
    node.done()
    return out


def _bridge(node: Node) -> BridgeConfig:
    d = BridgeConfig()
    origin_node = node.child("origin", None)
    origin = None
    if origin_node.value is not None:
        lat, lon, alt = origin_node.as_vec(3)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise origin_node.error(f"expected [lat_deg, lon_deg, alt_m], found {origin_node.value}")
        origin = (lat, lon, alt)
    out = BridgeConfig(
        rate_hz=node.get_float("rate_hz", d.rate_hz, gt=0.0, le=400.0),
        telemetry_rate_hz=(None if node.child("telemetry_rate_hz", None).value is None
                           else node.get_float("telemetry_rate_hz", gt=0.0, le=400.0)),
        monitor_rate_hz=node.get_float("monitor_rate_hz", d.monitor_rate_hz, ge=0.1, le=50.0),
        velocity_time_constant_s=node.get_float("velocity_time_constant_s", d.velocity_time_constant_s, ge=0.0, le=10.0),
        speed_max_m_s=node.get_float("speed_max_m_s", d.speed_max_m_s, gt=0.0, le=100.0),
        accel_max_m_s2=node.get_float("accel_max_m_s2", d.accel_max_m_s2, gt=0.0, le=50.0),
        altitude_gain_1_s=node.get_float("altitude_gain_1_s", d.altitude_gain_1_s, ge=0.0, le=10.0),
        min_separation_m=node.get_float("min_separation_m", d.min_separation_m, ge=0.0),
        lost_link_timeout_s=node.get_float("lost_link_timeout_s", d.lost_link_timeout_s, gt=0.0),
        lost_link_abort_s=node.get_float("lost_link_abort_s", d.lost_link_abort_s, gt=0.0),
        lost_link_action=node.get_str("lost_link_action", d.lost_link_action, choices=("hold", "abort")),
        stale_info_s=node.get_float("stale_info_s", d.stale_info_s, gt=0.0),
        position_jump_m=node.get_float("position_jump_m", d.position_jump_m, gt=0.0),
        position_jump_confirm_s=node.get_float("position_jump_confirm_s", d.position_jump_confirm_s, gt=0.0),
        on_position_jump=node.get_str("on_position_jump", d.on_position_jump, choices=("abort", "accept")),
        on_reboot=node.get_str("on_reboot", d.on_reboot, choices=("abort", "rejoin")),
        rejoin_timeout_s=node.get_float("rejoin_timeout_s", d.rejoin_timeout_s, gt=0.0),
        geofence_radius_m=node.get_float("geofence_radius_m", d.geofence_radius_m, gt=0.0),
        on_exit=node.get_str("on_exit", d.on_exit, choices=("hold", "land")),
        runup_s=node.get_float("runup_s", d.runup_s, ge=0.0, le=600.0),
        runup_gain_1_s=node.get_float("runup_gain_1_s", d.runup_gain_1_s, gt=0.0, le=10.0),
        runup_ic_s=(None if node.child("runup_ic_s", None).value is None
                    else node.get_float("runup_ic_s", gt=0.0, le=600.0)),
        velocity_gain=node.get_float("velocity_gain", d.velocity_gain, gt=0.1, le=2.0),
        velocity_gain_tau_s=node.get_float("velocity_gain_tau_s", d.velocity_gain_tau_s, gt=0.0, le=600.0),
        shortfall_gain_1_s=node.get_float("shortfall_gain_1_s", d.shortfall_gain_1_s, ge=0.0, le=10.0),
        shortfall_max_m_s=node.get_float("shortfall_max_m_s", d.shortfall_max_m_s, ge=0.0, le=20.0),
        altitude_hold=node.get_str("altitude_hold", d.altitude_hold, choices=("bridge", "autopilot")),
        formation_layer_m=node.get_float("formation_layer_m", d.formation_layer_m, ge=0.0, le=50.0),
        velocity_base_s=node.get_float("velocity_base_s", d.velocity_base_s, ge=0.0, le=60.0),
        leader_velocity_gain=node.get_float("leader_velocity_gain", d.leader_velocity_gain, ge=0.0, le=3.0),
        velocity_fusion_s=node.get_float("velocity_fusion_s", d.velocity_fusion_s, ge=0.0, le=60.0),
        drift_feedforward=node.get_float("drift_feedforward", d.drift_feedforward, ge=0.0, le=1.0),
        settle_floor_k=node.get_float("settle_floor_k", d.settle_floor_k, ge=0.0, le=10.0),
        settle_floor_m_s=node.get_float("settle_floor_m_s", d.settle_floor_m_s, ge=0.0, le=5.0),
        settle_window_s=node.get_float("settle_window_s", d.settle_window_s, ge=0.0, le=30.0),
        origin=origin,
        gcs=None if node.child("gcs", None).value is None else node.get_str("gcs"),
        view=None if node.child("view", None).value is None else str(node.child("view").value),
    )
    node.done()
    if out.lost_link_abort_s < out.lost_link_timeout_s:
        raise node.error("lost_link_abort_s must be >= lost_link_timeout_s", "lost_link_abort_s")
    return out


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _resolve_extends(data: dict, source: str, base_dir: Path | None, depth: int = 0) -> dict:
    """``extends: FILE`` (relative to the config, or ``paper-triangle`` for the embedded one)."""
    if "extends" not in data:
        return data
    ref = data["extends"]
    if not isinstance(ref, str) or not ref.strip():
        raise ConfigError(source, "extends", f"expected a file name, found {_show(ref)}")
    if depth > 5:
        raise ConfigError(source, "extends", "too many levels of extends")
    if ref in ("paper-triangle", "paper-triangle.yaml") and not (base_dir and (base_dir / ref).exists()):
        path = default_scenario_path()
    else:
        path = (base_dir or Path.cwd()) / ref
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(source, "extends", f"cannot read {ref!r}: {exc.strerror or exc}") from None
    base = parse_yaml(text, str(path))
    if not isinstance(base, dict):
        raise ConfigError(str(path), "", f"expected a mapping at the top level, found {_show(base)}")
    base = _resolve_extends(base, str(path), path.parent, depth + 1)
    rest = {k: v for k, v in data.items() if k != "extends"}
    return _deep_merge(_drop_replaced_formation(base, rest), rest)


def _drop_replaced_formation(base: dict, over: dict) -> dict:
    """A formation by shape and one by explicit slots are alternatives: the extending file's choice
    replaces the base's (its ``shape:`` drops the base's ``followers``/``pair_targets_m``, its
    ``followers:`` the base's shape keys) instead of merging into "both given"."""
    fb, fo = base.get("formation"), over.get("formation")
    if not (isinstance(fb, dict) and isinstance(fo, dict)):
        return base
    drop = (EXPLICIT_KEYS if "shape" in fo else ()) + (SHAPE_KEYS if "followers" in fo else ())
    if not drop:
        return base
    return {**base, "formation": {k: v for k, v in fb.items() if k not in drop}}


def load_scenario_text(
    text: str, source: str = "<string>", base_dir: Path | None = None, allow_unstable: bool = False
) -> Scenario:
    """Validate a scenario given as YAML text (``base_dir`` resolves ``extends``).

    ``allow_unstable`` accepts gains whose M1 + M2 is not Hurwitz (for
    ``mavswarm plan``, which reports that as a NO-GO instead of an error).
    """
    data = parse_yaml(text, source)
    if data is None:
        raise ConfigError(source, "", "the file is empty; expected a scenario mapping")
    if not isinstance(data, dict):
        raise ConfigError(source, "", f"expected a mapping at the top level, found {_show(data)}")
    data = _resolve_extends(data, source, base_dir)
    root = Node(data, source)
    try:
        return _build(root, allow_unstable)
    except ConfigError:
        raise
    except ValueError as exc:  # e.g. LinkParams invariants
        raise ConfigError(source, "", str(exc)) from None


def load_scenario(path: str | Path | None = None, allow_unstable: bool = False) -> Scenario:
    """Load and validate a scenario file (default: the embedded paper scenario).

    Raises
    ------
    ConfigError
        For a missing or unreadable file, invalid YAML, a wrong type or range,
        an unknown key, or an inconsistent or unstable formation.
    """
    p = default_scenario_path() if path is None else Path(path)
    source = str(path) if path is not None else "paper-triangle.yaml (embedded)"
    text = read_config_text(p, source)
    return load_scenario_text(text, source, Path(p).parent, allow_unstable)


def read_config_text(path: str | Path, source: str | None = None) -> str:
    """Read a config file as UTF-8; every failure is a one-line :class:`ConfigError`."""
    source = str(path) if source is None else source
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(source, "", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(source, "", "is a directory, expected a YAML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(source, "", f"cannot read: {exc.__class__.__name__}: {exc}") from None


def default_scenario_path() -> Path:
    """Path of the embedded paper scenario (``configs/paper-triangle.yaml``)."""
    return Path(str(resources.files("mavswarm.configs").joinpath("paper-triangle.yaml")))


# --------------------------------------------------------------------------- #
# plan.wind and plan.faults: the weather and the faults a plan's Monte Carlo draws
# --------------------------------------------------------------------------- #

WIND_MODELS = ("dryden", "sitl")  # sitl_mock.wind's turbulence models
MAX_DIRECTION_SETS = 32


@dataclass(frozen=True)
class PlanWind:
    """``plan.wind``: the wind every dry run of the plan flies in (at the flight altitude).

    ``direction_deg`` None (``random``): run ``k`` flies from direction set ``k % direction_sets``,
    ``direction_sets`` directions evenly spaced from an offset drawn from the plan's seed (the runs of one
    set share their take-off, assembly and run-up).
    """

    mean_m_s: float = 0.0
    gust_m_s: float = 0.0  # the turbulence's standard deviation (Dryden sigma_u = sigma_v)
    direction_deg: float | None = None  # where the wind comes from (deg true); None: random
    direction_sets: int = 8
    model: str = "dryden"

    def direction_of(self, k: int, offset_deg: float) -> float:
        """The direction run ``k`` flies in, given the plan's drawn offset."""
        if self.direction_deg is not None:
            return self.direction_deg
        return (offset_deg + 360.0 * (k % self.direction_sets) / self.direction_sets) % 360.0

    def describe(self) -> str:
        d = "a random direction" if self.direction_deg is None else f"from {self.direction_deg:g}°"
        return (f"{self.mean_m_s:g} m/s mean, {self.gust_m_s:g} m/s gusts ({self.model}), " + d
                + (f" (one of {self.direction_sets} a run)" if self.direction_deg is None else ""))


@dataclass(frozen=True)
class PlanFaults:
    """``plan.faults``: per run, the probability of each fault (on one follower drawn at random, at an instant
    drawn uniform over the formation's first ``within_s``)."""

    reboot: float = 0.0
    gps_glitch: float = 0.0
    gps_glitch_m: float = 3.0  # the jump, horizontal, in a random direction
    telemetry_loss: float = 0.0
    telemetry_loss_s: float = 2.0
    within_s: float | None = None  # None: half the Monte Carlo's formation horizon

    @property
    def any(self) -> bool:
        return self.reboot > 0 or self.gps_glitch > 0 or self.telemetry_loss > 0

    def describe(self) -> str:
        parts = [f"reboot {self.reboot:.0%}" if self.reboot else "",
                 f"GPS glitch of {self.gps_glitch_m:g} m {self.gps_glitch:.0%}" if self.gps_glitch else "",
                 f"telemetry lost for {self.telemetry_loss_s:g} s {self.telemetry_loss:.0%}"
                 if self.telemetry_loss else ""]
        return ", ".join(p for p in parts if p) + " of the runs"


def parse_plan_wind(node: Node) -> PlanWind | None:
    """``plan.wind``: ``{mean_m_s, gust_m_s (or turbulence_m_s), direction_deg (degrees, or random),
    direction_sets, model}``; absent or null: no wind."""
    if node.value is None:
        return None
    node._mapping()
    if node.has("gust_m_s") and node.has("turbulence_m_s"):
        raise node.error("give gust_m_s or turbulence_m_s (the same thing), not both", "turbulence_m_s")
    gust_key = "turbulence_m_s" if node.has("turbulence_m_s") else "gust_m_s"
    d = PlanWind()
    dn = node.child("direction_deg", "random")
    if isinstance(dn.value, str):
        if dn.value != "random":
            raise dn.error(f"expected a direction in degrees (where the wind comes from) or random, found "
                           f"{dn.value!r}")
        direction = None
    else:
        direction = dn.as_float(ge=-360.0, le=360.0) % 360.0
    out = PlanWind(mean_m_s=node.get_float("mean_m_s", ge=0.0, le=30.0),
                   gust_m_s=node.get_float(gust_key, d.gust_m_s, ge=0.0, le=15.0),
                   direction_deg=direction,
                   direction_sets=node.get_int("direction_sets", d.direction_sets, ge=1, le=MAX_DIRECTION_SETS),
                   model=node.get_str("model", d.model, choices=WIND_MODELS))
    node.done()
    return out


def parse_plan_faults(node: Node) -> PlanFaults | None:
    """``plan.faults``: ``{reboot, gps_glitch, telemetry_loss}`` (probabilities per run, 0..1), ``gps_glitch_m``,
    ``telemetry_loss_s``, ``within_s``; absent or null: none."""
    if node.value is None:
        return None
    node._mapping()
    d = PlanFaults()
    w = node.child("within_s", None)
    out = PlanFaults(reboot=node.get_float("reboot", d.reboot, ge=0.0, le=1.0),
                     gps_glitch=node.get_float("gps_glitch", d.gps_glitch, ge=0.0, le=1.0),
                     gps_glitch_m=node.get_float("gps_glitch_m", d.gps_glitch_m, gt=0.0, le=1000.0),
                     telemetry_loss=node.get_float("telemetry_loss", d.telemetry_loss, ge=0.0, le=1.0),
                     telemetry_loss_s=node.get_float("telemetry_loss_s", d.telemetry_loss_s, gt=0.0, le=600.0),
                     within_s=None if w.value is None else w.as_float(gt=0.0, le=3600.0))
    node.done()
    if not out.any:
        raise node.error("expected at least one fault with a probability above 0 (reboot, gps_glitch, "
                         "telemetry_loss)")
    return out
