"""Device profiles: the power and speed figures the cost model needs for one kind of device.

A profile says how much power a device draws idle and busy, which DVFS levels (frequency,
voltage, busy power) it can run at, the effective switched capacitance ``C_eff`` of the DVFS
energy formula ``E = C_eff·V²·f·T``, the radio's energy per byte, and how fast it runs our
workload relative to the bench host.

The shipped profiles (``scheduler/profiles/*.toml``) hold approximate figures from public specs
and measurements, named in each profile's ``sources``; they are good enough to rank placements,
not to report energy as measured. Every energy computed from them is *modelled*.

Consistency rules enforced on load (so a typo in a TOML file fails loudly, not as a silly
placement decision later): powers are positive and busy exceeds idle, levels are sorted by
strictly increasing frequency with non-decreasing voltage and busy power, the top level's busy
power is the profile's ``p_active_w``, and ``C_eff·V_top²·f_top`` is within 10 % of
``p_active_w − p_idle_w`` (the dynamic power at the top level).
"""

from __future__ import annotations

import itertools
import os
import tomllib
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

__all__ = [
    "DeviceProfile",
    "DvfsLevel",
    "ProfileError",
    "list_profiles",
    "load_profile",
]

# Relative tolerances of the consistency checks (see the module docstring).
_TOP_POWER_REL_TOL = 0.01
_C_EFF_REL_TOL = 0.10


class ProfileError(ValueError):
    """A device profile could not be found, parsed or validated."""


class DvfsLevel(BaseModel):
    """One DVFS operating point: the device's total busy power when running at this frequency."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    frequency_hz: float = Field(gt=0)
    voltage_v: float = Field(gt=0)
    p_active_w: float = Field(gt=0)


class DeviceProfile(BaseModel):
    """Power, DVFS and speed figures for one kind of device (all powers are whole-device).

    ``p_active_w`` is the busy power at the top DVFS level; ``relative_speed`` is the device's
    throughput on our workload relative to the bench host (per-frame time on the device =
    time on the bench host / ``relative_speed``). ``battery_wh`` is ``None`` for mains power.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str = Field(min_length=1)
    description: str = Field(min_length=1)
    sources: tuple[str, ...] = Field(min_length=1)
    p_idle_w: float = Field(gt=0)
    p_active_w: float = Field(gt=0)
    dvfs_levels: tuple[DvfsLevel, ...] = Field(min_length=1)
    c_eff_f: float = Field(gt=0)
    radio_j_per_byte: float = Field(ge=0)
    relative_speed: float = Field(gt=0)
    battery_wh: float | None = Field(default=None, gt=0)
    cores: int = Field(ge=1)

    @model_validator(mode="after")
    def _check_consistency(self) -> DeviceProfile:
        if self.p_active_w <= self.p_idle_w:
            raise ValueError(f"p_active_w ({self.p_active_w}) must exceed p_idle_w ({self.p_idle_w})")
        levels = self.dvfs_levels
        for lower, upper in itertools.pairwise(levels):
            if upper.frequency_hz <= lower.frequency_hz:
                raise ValueError(
                    "dvfs_levels must be sorted by strictly increasing frequency_hz, got "
                    f"{lower.frequency_hz} then {upper.frequency_hz}"
                )
            if upper.voltage_v < lower.voltage_v:
                raise ValueError(
                    f"dvfs_levels voltage must not fall as frequency rises: {lower.voltage_v} V at "
                    f"{lower.frequency_hz} Hz, {upper.voltage_v} V at {upper.frequency_hz} Hz"
                )
            if upper.p_active_w < lower.p_active_w:
                raise ValueError(
                    f"dvfs_levels p_active_w must not fall as frequency rises: {lower.p_active_w} W "
                    f"then {upper.p_active_w} W"
                )
        for level in levels:
            if level.p_active_w <= self.p_idle_w:
                raise ValueError(
                    f"dvfs level at {level.frequency_hz} Hz has p_active_w {level.p_active_w} W, "
                    f"not above p_idle_w {self.p_idle_w} W"
                )
        top = levels[-1]
        if abs(top.p_active_w - self.p_active_w) > _TOP_POWER_REL_TOL * self.p_active_w:
            raise ValueError(
                f"the top dvfs level's p_active_w ({top.p_active_w} W) must equal the profile's "
                f"p_active_w ({self.p_active_w} W)"
            )
        dynamic_w = self.p_active_w - self.p_idle_w
        modelled_w = self.c_eff_f * top.voltage_v**2 * top.frequency_hz
        if abs(modelled_w - dynamic_w) > _C_EFF_REL_TOL * dynamic_w:
            raise ValueError(
                f"c_eff_f {self.c_eff_f} F gives C_eff·V²·f = {modelled_w:.4g} W at the top level, "
                f"more than {_C_EFF_REL_TOL:.0%} away from p_active_w - p_idle_w = {dynamic_w:.4g} W"
            )
        return self

    @property
    def top_level(self) -> DvfsLevel:
        """The fastest DVFS level (the one ``p_active_w`` describes)."""
        return self.dvfs_levels[-1]

    def nearest_level(self, frequency_hz: float) -> tuple[int, DvfsLevel]:
        """The index and level closest in frequency to ``frequency_hz`` (a reported clock)."""
        if not frequency_hz > 0:
            raise ProfileError(f"frequency_hz must be > 0, got {frequency_hz!r}")
        index = min(
            range(len(self.dvfs_levels)),
            key=lambda i: abs(self.dvfs_levels[i].frequency_hz - frequency_hz),
        )
        return index, self.dvfs_levels[index]

    def scaled_time_s(self, t_bench_s: float) -> float:
        """Estimate the time on this device of work that took ``t_bench_s`` on the bench host."""
        if not t_bench_s >= 0:
            raise ProfileError(f"t_bench_s must be >= 0, got {t_bench_s!r}")
        return t_bench_s / self.relative_speed


def _profiles_dir() -> Traversable:
    return resources.files(__package__ or "scheduler") / "profiles"


MAX_PROFILE_BYTES = 64 * 1024  # a profile is a few hundred bytes


def list_profiles() -> list[str]:
    """Names of the shipped profiles (the TOML file stems), sorted."""
    return sorted(
        entry.name.removesuffix(".toml")
        for entry in _profiles_dir().iterdir()
        if entry.is_file() and entry.name.endswith(".toml")
    )


def _looks_like_path(name_or_path: str | os.PathLike[str]) -> bool:
    if isinstance(name_or_path, os.PathLike):
        return True
    return name_or_path.endswith(".toml") or "/" in name_or_path or os.sep in name_or_path


def load_profile(name_or_path: str | os.PathLike[str]) -> DeviceProfile:
    """Load a shipped profile by name (see :func:`list_profiles`) or any profile TOML file by path.

    Raises :class:`ProfileError` (a ``ValueError``) naming the profile when it is unknown, is
    not valid TOML, or fails validation.
    """
    if _looks_like_path(name_or_path):
        path = Path(name_or_path)
        if path.suffix != ".toml":
            raise ProfileError(f"profile file {str(path)!r} must be a .toml file")
        if not path.is_file():
            raise ProfileError(f"profile file {str(path)!r} does not exist")
        if path.stat().st_size > MAX_PROFILE_BYTES:  # (a name in a remote node's telemetry)
            raise ProfileError(f"profile file {str(path)!r} is over {MAX_PROFILE_BYTES} bytes")
        source = str(path)
        text = path.read_text(encoding="utf-8")
    else:
        name = str(name_or_path)
        entry = _profiles_dir() / f"{name}.toml"
        if not entry.is_file():
            raise ProfileError(f"unknown device profile {name!r}; shipped profiles: {list_profiles()}")
        source = name
        text = entry.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"device profile {source!r} is not valid TOML: {exc}") from exc
    try:
        return DeviceProfile.model_validate(data)
    except ValidationError as exc:
        # Where and what, not the values: a path may come from a remote node's telemetry, and
        # the message is logged and published in the scheduler's status.
        what = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or '(top level)'}: {e['msg']}"
            for e in exc.errors(include_input=False, include_url=False)[:5]
        )
        raise ProfileError(f"device profile {source!r} is invalid: {what}") from exc
