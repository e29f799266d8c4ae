"""Helpers of the compose bench tests: running Compose, the engine, one running project.

Kept out of conftest.py so that the tests can import ``Bench`` for their type hints.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tarfile
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"
TOOLS = (
    ("dockerd", "docker.io"),
    ("docker-compose", "docker-compose"),
    ("debootstrap", "debootstrap"),
    ("tc", "iproute2"),  # the emulated uplinks (services/linkshape.py)
)
# Knobs of docker-compose.yml and the services' own settings: a developer's shell must not
# change what the bench runs.
_STRIPPED_ENV_PREFIXES = ("EDGERECON_", "COMPOSE_", "DOCKER_HOST", "DOCKER_CONTEXT")
_STRIPPED_ENV = {"BASE_IMAGE", "EDGE_SPLIT", "EDGE0_CPUS", "EDGE1_CPUS", "SCENE_FRAMES", "SCENE_LAPS"}


def run_cmd(cmd: list[str], timeout_s: float, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False, **kw)


def tail(text: str, n: int = 25) -> str:
    return "\n".join(text.strip().splitlines()[-n:])


def engine_answers() -> bool:
    if shutil.which("docker") is None:
        return False
    try:
        return run_cmd(["docker", "info", "--format", "{{.ServerVersion}}"], 20).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def install_tools() -> None:
    missing = [pkg for cmd, pkg in TOOLS if shutil.which(cmd) is None]
    if not missing:
        return
    if shutil.which("apt-get") is None:
        pytest.skip(f"no Docker engine can run here: {', '.join(missing)} missing and no apt-get")
    sudo = [] if os.geteuid() == 0 else ["sudo", "-n"]
    env = os.environ | {"DEBIAN_FRONTEND": "noninteractive"}
    install = [*sudo, "apt-get", "install", "-y", "-qq", *missing]
    res = run_cmd(install, 900, env=env)
    if res.returncode != 0:  # a stale or empty package list: update once, then retry
        run_cmd([*sudo, "apt-get", "update", "-qq"], 600, env=env)
        res = run_cmd(install, 900, env=env)
    if res.returncode != 0:
        pytest.fail(f"apt-get install {' '.join(missing)} failed:\n{tail(res.stdout + res.stderr)}")


def compose_command() -> list[str]:
    """``docker compose`` (v2 plugin) where it exists, else ``docker-compose`` (v1)."""
    if run_cmd(["docker", "compose", "version"], 30).returncode == 0:
        return ["docker", "compose"]
    return ["docker-compose"]


def clean_env() -> dict[str, str]:
    return {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(_STRIPPED_ENV_PREFIXES) and k not in _STRIPPED_ENV
    }


@dataclass
class Bench:
    """One running compose project: CLI calls, containers through the Docker SDK, status."""

    project: str
    compose_cmd: list[str]
    env: dict[str, str]
    client: Any  # docker.DockerClient
    timings_s: dict[str, float] = field(default_factory=dict)

    def compose(self, *args: str, timeout_s: float = 300.0, check: bool = True) -> str:
        cmd = [*self.compose_cmd, "-p", self.project, "-f", str(COMPOSE_FILE), *args]
        res = run_cmd(cmd, timeout_s, env=self.env, cwd=ROOT)
        out = res.stdout + res.stderr
        if check and res.returncode != 0:
            shown = " ".join(cmd[len(self.compose_cmd) :])
            raise AssertionError(f"{shown} failed ({res.returncode}):\n{tail(out)}")
        return res.stdout

    def container(self, service: str) -> Any:
        found = self.client.containers.list(
            all=True,
            filters={
                "label": [
                    f"com.docker.compose.project={self.project}",
                    f"com.docker.compose.service={service}",
                ]
            },
        )
        if len(found) != 1:
            raise AssertionError(f"expected one container of {service}, found {len(found)}")
        return found[0]

    def health(self, service: str) -> str:
        c = self.container(service)
        c.reload()
        if c.status != "running":
            return c.status
        return str(((c.attrs.get("State") or {}).get("Health") or {}).get("Status", "none"))

    def status(self, service: str) -> dict[str, Any] | None:
        """The node's NodeStatus (as JSON) through its own container; None while it has none."""
        c = self.container(service)
        c.reload()
        if c.status != "running":
            return None
        _rc, out = c.exec_run(["edgerecon-healthcheck", "--json", "--timeout", "5"])
        line = out.decode(errors="replace").strip().splitlines()[-1:] if out else []
        if not line or not line[0].startswith("{"):
            return None
        return json.loads(line[0])

    def copy_out(self, service: str, path: str, dest_dir: Path) -> Path:
        """One file out of a container (or the volume mounted there) into ``dest_dir``."""
        stream, _stat = self.container(service).get_archive(path)
        with tempfile.TemporaryFile() as fh:
            for chunk in stream:
                fh.write(chunk)
            fh.seek(0)
            with tarfile.open(fileobj=fh) as tar:
                member = tar.getmembers()[0]
                src = tar.extractfile(member)
                assert src is not None, f"{service}:{path} is not a regular file"
                out = dest_dir / Path(path).name
                out.write_bytes(src.read())
        return out

    def logs(self, n: int = 40) -> str:
        return self.compose("logs", "--no-color", "--tail", str(n), timeout_s=60, check=False)

    def wait_for(self, what: str, predicate: Callable[[], Any], timeout_s: float, poll_s: float = 3.0) -> Any:
        """Poll until ``predicate`` returns something truthy; fail with the services' logs."""
        t0 = time.monotonic()
        last: Any = None
        while time.monotonic() - t0 < timeout_s:
            try:
                last = predicate()
            except AssertionError:
                raise
            except Exception as e:  # a container restarting, an exec racing its exit
                last = f"{type(e).__name__}: {e}"
            if last and not isinstance(last, str):
                self.timings_s[what] = time.monotonic() - t0
                return last
            time.sleep(poll_s)
        raise AssertionError(
            f"timed out after {timeout_s:.0f} s waiting for {what} (last: {last})\n{self.logs()}"
        )
