"""The one validated configuration of edgerecon.

Small sections composed into one ``Settings`` object. Values come, in rising priority, from the
defaults, a JSON file (``--config``), environment variables with the prefix ``EDGERECON_`` and
``__`` between nested names (``EDGERECON_EDGE__PARAMS__FUSION__VOXEL_SIZE_M=0.01``), and command-line
flags. The resolved configuration is written next to every result (``config.json``).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, SettingsConfigDict, SettingsError

from cloud_node.fusion import CloudParams
from edge_node.pipeline import EdgeParams, check_fragment_room
from proto.codec import Limits

#: The longest a time setting (``*_s``) may be: about 116 days. Longer ones (1e300 s) overflowed
#: the services' waits (threading's timeouts) and killed their threads while a run went on.
MAX_SECONDS = 1e7


def _seconds_at_most(value: Any) -> Any:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > MAX_SECONDS:
        raise ValueError(f"must be at most {MAX_SECONDS:.0e} s (about 116 days), got {value:g}")
    return value


class _Section(BaseModel):
    """A section of the configuration: a misspelt option in it is an error, not ignored; an
    infinite, NaN or absurdly long value too."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="after")
    @classmethod
    def _seconds_bounded(cls, value: Any, info: ValidationInfo) -> Any:
        return _seconds_at_most(value) if str(info.field_name).endswith("_s") else value


class ZenohSection(_Section):
    """How a process joins Zenoh (the same flags as zenoh-python's examples)."""

    mode: Literal["peer", "client", "router"] = Field(
        "client",
        description="how this process joins Zenoh: as a client of a router, as a peer, or as the router",
    )
    connect: list[str] = Field(
        default_factory=list, description="Zenoh endpoints to connect to (tcp/<host>:<port>)"
    )
    listen: list[str] = Field(
        default_factory=list, description="Zenoh endpoints to listen on (tcp/<host>:<port>)"
    )
    config_file: Path | None = Field(
        None, description="Zenoh config file to start from; the settings of this section are applied on top"
    )
    cfg: list[str] = Field(default_factory=list, description="extra KEY:JSON5 settings")
    multicast_scouting: bool = Field(
        False, description="let Zenoh discover other nodes by multicast scouting"
    )
    tls_certs_dir: Path | None = Field(
        None,
        description="mutual TLS: folder with ca.pem and <node id>.pem/.key (python -m services.certs); "
        "endpoints must then be tls/<host>:<port>",
    )
    access_control_edges: list[str] | None = Field(
        None, description="router with mTLS: enforce services.security's access control for these edge ids"
    )
    adminspace: bool = Field(
        True,
        description="a router answers read-only queries on its admin space (zenoh get -s '@/**': "
        "its sessions, links and metrics); with zenoh.config_file, the file decides",
    )

    @field_validator("cfg")
    @classmethod
    def _cfg_pairs(cls, v: list[str]) -> list[str]:
        for item in v:
            if ":" not in item:
                raise ValueError(f"zenoh cfg entry {item!r} is not KEY:JSON5")
        return v


class EdgeSection(_Section):
    id: str = Field(
        "edge0",
        pattern=r"^[A-Za-z0-9_-]{1,64}$",
        description="this edge's node id (names its fragment stream and keys, its TLS certificate, its logs)",
    )
    dataset: str = Field(
        "synthetic",
        description="frame source: a TUM-layout folder, synthetic[:preset], or live "
        "(camera, realsense, k4a, replay:PATH[@RATE])",
    )
    start: int = Field(0, ge=0, description="index of the first source frame the edge reads")
    stop: int | None = Field(
        None, ge=1, description="source frame index to stop before (exclusive); None reads to the end"
    )
    stride: int = Field(1, ge=1, description="read every stride-th frame from start (1: every frame)")
    realtime: bool = Field(False, description="pace frames at the source's frame rate")
    serve_only: bool = Field(False, description="read no frames: only fuse frames peers offload here")
    profile: str = Field(
        "bench-host",
        description="device profile (a shipped name or a TOML path) for the energy model and the scheduler",
    )
    ack_timeout_s: float = Field(
        2.0, gt=0, description="seconds to wait for the cloud's ack of a fragment before re-sending it"
    )
    ack_backoff_max_s: float = Field(
        8.0, gt=0, description="re-send waits double per attempt (from ack_timeout_s) up to this"
    )
    outbox_memory_bytes: int = Field(64 * 1024 * 1024, ge=0, description="unacked bytes kept in memory")
    spill_dir: Path = Field(Path("edge-spill"), description="where unacked fragments spill past that")
    follow_scheduler: bool = Field(
        True,
        description="follow the scheduler's decisions (cloud, peer:, cloud-via:); false: always fuse locally",
    )
    offload_done_timeout_s: float = Field(
        60.0,
        gt=0,
        description="seconds an offload target has to close a session before the edge falls back to local",
    )
    decision_timeout_s: float = Field(6.0, gt=0, description="no decision this long: fall back to local")
    drain_timeout_s: float = Field(
        120.0,
        gt=0,
        description="seconds the edge waits at the end of its stream for every fragment to be acknowledged",
    )
    resume_from_cloud: bool = Field(
        True,
        description="ask the cloud at start how far this edge's stream is stored (a restarted edge): "
        "a recording or replay goes on after its last stored frame instead of from frame 0; a "
        "camera numbers its fragments and frames on after the newest stored ones, its first frame "
        "posed where that one's last frame was",
    )
    resume_timeout_s: float = Field(
        30.0,
        gt=0,
        description="how long to wait for the cloud's answer (it comes behind the frames the cloud "
        "still holds of this edge's last run; with no cloud up the query ends at once)",
    )
    drop_behind_s: float | None = Field(
        None,
        gt=0,
        description="realtime only: drop a frame (counted in frames_dropped) when the edge is more "
        "than this late for it, like a camera driver's full queue (0.5 suits a live camera); "
        "None (default) never drops, so that a replay fuses every frame however loaded the host",
    )
    link_rate_limit_bps: float | None = Field(
        None, gt=0, description="emulated uplink: token bucket on every payload this edge puts"
    )
    link_rate_schedule: list[tuple[float, float]] = Field(
        default_factory=list,
        description="mid-run link changes [(t_s, bps), ...], t_s from the first frame",
    )
    lan_rate_limit_bps: float | None = Field(
        None,
        gt=0,
        description="emulated local network to peer edges (frames offloaded to a peer); "
        "None: peers are reached over the uplink's limit",
    )
    link_burst_bytes: int = Field(1500, ge=1, description="token bucket depth (one MTU: no burst credit)")
    cpu_share: float = Field(
        1.0, gt=0, le=1, description="emulated weak CPU: duty-cycle throttle, busy s / (busy + stall) s"
    )
    cpu_affinity: list[int] | None = Field(None, description="pin the edge process to these CPUs")
    battery_pct: float | None = Field(
        None, ge=0, le=100, description="emulated battery level reported in telemetry"
    )
    params: EdgeParams = Field(default_factory=EdgeParams)

    @field_validator("link_rate_schedule")
    @classmethod
    def _schedule(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for t_s, bps in v:
            if not (math.isfinite(t_s) and math.isfinite(bps)) or t_s < 0 or bps <= 0:
                raise ValueError(f"link_rate_schedule entry ({t_s}, {bps}) needs t_s >= 0 and bps > 0")
        return sorted(v)


class RefineSection(_Section):
    """Optional surface refinement of the cloud's mesh (data term + λ·Laplacian, d_min spacing).

    The cloud holds no raw depth, so it refines against the surface points of its own fused TSDF;
    the case-study bench (`edgerecon bench casestudy`) refines against the observed depth points.
    """

    enabled: bool = Field(
        False, description="refine the cloud's mesh against its TSDF's surface points before writing it"
    )
    lam: float = Field(
        3.0,
        ge=0,
        description="weight λ of the Laplacian smoothness term against the data term (0: data alone)",
    )
    d_min_m: float = Field(
        0.004, ge=0, description="minimum spacing of mesh vertices in metres: closer vertices are merged"
    )
    iterations: int = Field(
        4, ge=0, description="refinement iterations per mesh (re-associate the points, then solve)"
    )
    method: Literal["cg", "gd"] = Field(
        "cg", description="solver: cg (conjugate gradients) or gd (gradient descent)"
    )


class CloudSection(_Section):
    id: str = Field(
        "cloud",
        pattern=r"^[A-Za-z0-9_-]{1,64}$",
        description="the cloud's node id (its keys, TLS certificate and logs; "
        "edges look for the cloud by it)",
    )
    store_path: Path = Field(
        Path("cloud-store/fragments.sqlite"),
        description="SQLite file of the cloud's durable fragment store (reloaded at start)",
    )
    output_dir: Path = Field(
        Path("cloud-out"),
        description="folder the cloud writes mesh.ply, trajectory.txt and cloud_stats.json to",
    )
    mesh_interval_s: float = Field(
        2.0,
        ge=0,
        description="minimum seconds between mesh rebuilds "
        "(also paces pose-graph optimisation and join planning)",
    )
    shed_inbox_depth: int = Field(
        4,
        ge=0,
        description="load shedding: while more fragments than this wait, verify only "
        "shed_loop_candidates loop candidates per fragment (counted in loop_closures.shed)",
    )
    shed_loop_candidates: int = Field(
        1,
        ge=0,
        le=20,
        description="loop candidates verified per fragment while shedding load (see shed_inbox_depth)",
    )
    shed_all_depth: int = Field(
        16,
        ge=0,
        description="while more fragments than this wait, verify no loop candidates at all "
        "(odometry and fusion only; counted in loop_closures.shed)",
    )
    refuse_budget_s: float = Field(
        1.0,
        gt=0,
        description="seconds of re-fusing moved fragments (after a pose-graph optimisation) per "
        "turn of the cloud's loop; the largest moves first, the rest in later turns, stopping early "
        "when a fragment waits",
    )
    fast_path_nice: int = Field(
        -10,
        ge=-20,
        le=19,
        description="nice of the cloud's fast path (store, fuse, mesh, publish) and of its worker "
        "for offloaded frames where the process "
        "may raise its priority (root or CAP_SYS_NICE; else ignored): on a host shared with edges "
        "the cloud's fragments go first, as on its own machine (within the cloud's session: see "
        "session_boost); 0 leaves it at the default",
    )
    session_boost: bool = Field(
        False,
        description="give the cloud's session nice fast_path_nice while it stores, fuses or meshes "
        "a fragment, where it leads its own session and the kernel schedules by session "
        "(autogroup): on a host shared with edges its fragments then reach the mesh sooner, and "
        "the edges get less of the CPU (see docs/ARCHITECTURE.md)",
    )
    slow_path_nice: int = Field(
        5,
        ge=0,
        le=19,
        description="nice of the worker that verifies loop candidates and registers maps "
        "(behind the fast path; join checks go back to the default priority where permitted)",
    )
    grid_initial_blocks: int = Field(
        4096,
        ge=1,
        description="room (voxel blocks) of the world's grid, made at the cloud's start (336 MB "
        "at 16³ blocks, zero-filled): a grid that outgrows its room re-hashes every block on the "
        "fast path (an edge's own grid, made while no fragment waits, has Open3D's 1024)",
    )
    profile: str = Field("bench-host", description="device profile; cloud-gpu-server for a real cloud")
    params: CloudParams = Field(default_factory=CloudParams)
    refine: RefineSection = Field(default_factory=RefineSection)


class SchedulerSection(_Section):
    id: str = Field(
        "scheduler",
        pattern=r"^[A-Za-z0-9_-]{1,64}$",
        description="the scheduler's node id (its keys, TLS certificate and logs)",
    )
    alpha: float = Field(
        1.0, ge=0, le=1e6, description="weight α (per second) of latency in the placement cost α·L + β·E"
    )
    beta: float = Field(
        1.0, ge=0, le=1e6, description="weight β (per joule) of energy in the placement cost α·L + β·E"
    )
    hysteresis: float = Field(
        0.15,
        ge=0,
        lt=1,
        description="relative margin by which another placement must beat an edge's current one",
    )
    min_dwell_s: float = Field(
        2.0,
        ge=0,
        description="seconds an edge holds a placement before it may switch (doubles on a switch back)",
    )
    stale_after_s: float = Field(5.0, gt=0, description="telemetry older than this many seconds is dropped")
    decide_interval_s: float = Field(
        0.5, gt=0, description="seconds between decisions (sooner when a node is lost or a new edge reports)"
    )
    peers: bool = Field(True, description="offer every edge as a peer target (placement peer:<id>)")
    relays: bool = Field(
        True,
        description="offer the cloud over a peer edge's uplink (placement cloud-via:<id>) to an edge "
        "that has measured a local network apart from its uplink",
    )
    fixed_placement: str | None = Field(
        None,
        pattern=r"^(local|cloud|peer:[A-Za-z0-9_-]{1,64}|cloud-via:[A-Za-z0-9_-]{1,64})$",
        description="publish this placement for every edge instead of deciding (fixed-placement runs);"
        " empty means decide",
    )

    @field_validator("fixed_placement", mode="before")
    @classmethod
    def _empty_is_free(cls, v: object) -> object:
        # docker-compose passes ${FIXED_PLACEMENT:-} as an empty string when it is unset.
        return None if isinstance(v, str) and not v.strip() else v

    @model_validator(mode="after")
    def _peer_placement_needs_peers(self) -> SchedulerSection:
        # The scheduler publishes peer:<id> / cloud-via:<id> only once it has heard that peer as
        # a target, which it keeps only with peers on: otherwise every edge would stay local.
        fixed = self.fixed_placement or ""
        if fixed.startswith(("peer:", "cloud-via:")) and not self.peers:
            raise ValueError(f"scheduler.fixed_placement {fixed!r} needs scheduler.peers true")
        return self


class SealingSection(_Section):
    """End-to-end sealing (ChaCha20-Poly1305, proto/sealing.py) of fragments and offloaded frames,
    edge to cloud (or peer), on top of TLS: the router and relays see only sealed bytes."""

    enabled: bool = Field(
        False,
        description="seal fragments and offloaded frames end to end (needs key_file, the same on every node)",
    )
    key_file: Path | None = Field(None, description="32-byte key: raw, 64 hex digits or base64")

    @field_validator("key_file")
    @classmethod
    def _exists(cls, v: Path | None) -> Path | None:
        if v is not None and not Path(v).is_file():
            raise ValueError(f"sealing key file {v} does not exist (make one: edgerecon seal-key --out FILE)")
        if v is not None:
            from proto.sealing import load_key

            load_key(v)  # a key of the wrong length is one line now, not a node's traceback
        return v

    @model_validator(mode="after")
    def _key_when_enabled(self) -> SealingSection:
        if self.enabled and self.key_file is None:
            raise ValueError("sealing.enabled needs sealing.key_file")
        return self


class RunSection(_Section):
    edges: int = Field(
        2,
        ge=1,
        le=64,
        description="edge processes a local run starts, each taking part of the sequence (--edges overrides)",
    )
    tls: bool = Field(False, description="mTLS + access control between the local run's processes")
    seal: bool = Field(False, description="seal fragments and frames end to end with a fresh key")
    port: int = Field(0, ge=0, le=65535, description="router TCP port; 0 picks a free one")
    startup_timeout_s: float = Field(
        60.0,
        gt=0,
        description="seconds a local run waits for the router, then the cloud and scheduler, to come up",
    )
    timeout_s: float = Field(1800.0, gt=0, description="seconds a local run may take before it fails")
    quiet: bool = Field(False, description="a local run shows no progress bars or console messages")
    edge_frames: list[int] | None = Field(
        None,
        description="frames per edge (one entry per edge, 0 = an idle edge that only serves peers); "
        "None splits the sequence evenly",
    )
    edge_overrides: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="per-edge EdgeSection fields, e.g. {'edge1': {'cpu_share': 0.25}}"
    )

    @field_validator("edge_overrides")
    @classmethod
    def _overrides_are_edge_fields(cls, v: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        """Checked here, not only when the run starts that edge: a misspelt field is named at once."""
        for edge_id, fields in v.items():
            try:
                EdgeSection.model_validate(fields)
            except ValidationError as e:
                err = e.errors()[0]
                where = ".".join(str(x) for x in err["loc"])
                raise ValueError(f"edge {edge_id!r}: {where}: {err['msg']}") from e
        return v


class Settings(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix="EDGERECON_", env_nested_delimiter="__", extra="forbid", allow_inf_nan=False
    )

    site: str = Field(
        "local",
        pattern=r"^[A-Za-z0-9_-]{1,64}$",
        description="deployment name: the key-expression segment of all its messages "
        "(sites may share a router)",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        "INFO", description="log level of the services"
    )
    telemetry_interval_s: float = Field(
        1.0, gt=0, description="seconds between the telemetry reports of the edges and the cloud"
    )
    max_payload_bytes: int = Field(
        64 * 1024 * 1024, ge=1024, description="largest encoded message, in bytes, a node sends or accepts"
    )
    zenoh: ZenohSection = Field(default_factory=ZenohSection)
    edge: EdgeSection = Field(default_factory=EdgeSection)
    cloud: CloudSection = Field(default_factory=CloudSection)
    scheduler: SchedulerSection = Field(default_factory=SchedulerSection)
    run: RunSection = Field(default_factory=RunSection)
    sealing: SealingSection = Field(default_factory=SealingSection)

    @field_validator("telemetry_interval_s", mode="after")
    @classmethod
    def _interval_bounded(cls, value: float) -> float:
        return _seconds_at_most(value)

    @model_validator(mode="after")
    def _fragments_fit(self) -> Settings:
        # Every fragment a node makes must be one the others accept: its block budget is cut to
        # fit the limits; settings that leave too little room for a frame's blocks are refused
        # here, at the start, not by the first fragment or frame that would not fit.
        check_fragment_room(self.edge.params, self.fragment_bytes_limit())
        return self

    def limits(self) -> Limits:
        return Limits(max_payload_bytes=self.max_payload_bytes)

    def fragment_bytes_limit(self) -> int:
        """The most bytes a fragment may take: its encoding (``max_payload_bytes``) and its
        arrays decoded (``Limits.max_decoded_bytes``) must both fit."""
        limits = self.limits()
        return min(limits.max_payload_bytes, limits.max_decoded_bytes)


def _deep_update(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_update(out[k], v)
        else:
            out[k] = v
    return out


def load_settings(config_file: Path | None = None, overrides: dict[str, Any] | None = None) -> Settings:
    """Defaults < ``config_file`` (JSON) < environment < ``overrides`` (nested dict)."""
    data: dict[str, Any] = {}
    if config_file is not None:
        try:
            data = json.loads(Path(config_file).read_text(encoding="utf-8"))
        except FileNotFoundError as e:
            raise ValueError(f"{config_file}: config file not found") from e
        except IsADirectoryError as e:
            raise ValueError(f"{config_file}: is a folder, not a config file") from e
        except OSError as e:
            raise ValueError(f"{config_file}: cannot read the config file ({e.strerror or e})") from e
        except UnicodeDecodeError as e:
            raise ValueError(f"{config_file}: not valid JSON (not UTF-8 text: byte {e.start})") from e
        except json.JSONDecodeError as e:
            raise ValueError(f"{config_file}: not valid JSON ({e.msg} at line {e.lineno})") from e
        if not isinstance(data, dict):
            raise ValueError(
                f"{config_file}: the top level must be a JSON object of settings "
                f'(e.g. {{"edge": {{...}}}}), got {type(data).__name__}'
            )
    check_environment()
    try:
        env = Settings().model_dump(exclude_unset=True)  # what the environment set
    except SettingsError as e:  # a list or dict setting's value is not JSON: name the variable
        field = str(e).split('"')[1] if str(e).count('"') >= 2 else ""
        named = sorted(v for v in os.environ if v.upper().startswith(f"EDGERECON_{field.upper()}"))
        raise ValueError(
            f"environment variable {' or '.join(named) or 'EDGERECON_*'}: not valid JSON "
            "(a list or dict setting takes JSON: '[\"tcp/10.0.0.1:7447\"]', "
            '\'{"edge1": {"cpu_share": 0.5}}\')'
        ) from None
    merged = _deep_update(_deep_update(data, env), overrides or {})
    return Settings(**merged)


# EDGERECON_* variables that are not settings: the compose file's image, the compiled kernels'
# switch (cloud_node/kernels.py), the tests' data folder (either name).
NOT_SETTINGS_ENV = ("EDGERECON_IMAGE", "EDGERECON_NUMBA", "EDGERECON_DATA_DIR", "EDGERECON_DATA")


def check_environment() -> None:
    """Refuse an ``EDGERECON_*`` variable that names no setting (``EDGERECON_EDGE_ID``, one
    underscore, or a misspelt section): the settings would ignore it. Names inside a section
    are checked by the settings themselves (extra fields are forbidden)."""
    import difflib

    top = {name.upper() for name in Settings.model_fields}
    known = sorted(top)
    for var in sorted(os.environ):
        if not var.upper().startswith("EDGERECON_") or var.upper() in NOT_SETTINGS_ENV:
            continue
        head = var[len("EDGERECON_") :].split("__", 1)[0].upper()
        if head in top:
            continue
        hint = ""
        for section in known:
            if head.startswith(section + "_") and "__" not in var:
                inner = head[len(section) + 1 :]
                hint = f" (a name inside a section takes two underscores: EDGERECON_{section}__{inner})"
                break
        else:
            close = difflib.get_close_matches(head, known, n=1)
            if close:
                hint = f" (did you mean EDGERECON_{close[0]}{var[len('EDGERECON_') + len(head) :]}?)"
        raise ValueError(f"environment variable {var} names no setting{hint}")


def write_settings(settings: Settings, path: Path) -> None:
    path.write_text(json.dumps(settings.model_dump(mode="json"), indent=2) + "\n")


def describe_options(model: type[BaseModel] = Settings, prefix: str = "") -> list[tuple[str, Any, str]]:
    """Every option of ``model``, nested sections flattened: ``(dotted name, default, meaning)``,
    in declaration order (what ``edgerecon config --options`` prints)."""
    out: list[tuple[str, Any, str]] = []
    for name, info in model.model_fields.items():
        sub = info.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            out.extend(describe_options(sub, f"{prefix}{name}."))
            continue
        default = info.get_default(call_default_factory=True)
        if isinstance(default, Path):
            default = str(default)
        out.append((f"{prefix}{name}", default, info.description or ""))
    return out
