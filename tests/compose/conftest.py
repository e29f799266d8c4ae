"""A Docker engine and a running compose bench for the tests in this folder.

What the engine needs is installed and started here (as the project's own files must do on a
fresh machine): Debian's docker.io, docker-compose and debootstrap through apt-get when missing,
and ``dockerd`` when none answers (stopped again at the end of the session). The tests are
skipped only where no engine can run at all (no apt-get to install one, or a dockerd that
cannot start, e.g. without the privileges for namespaces and cgroups); any other failure fails.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Iterator

import pytest
from compose_bench import (
    ROOT,
    Bench,
    clean_env,
    compose_command,
    engine_answers,
    install_tools,
    run_cmd,
    tail,
)

BUILD_TIMEOUT_S = 1500.0  # first build: debootstrap + wheelhouse + image
UP_TIMEOUT_S = 600.0
DOWN_TIMEOUT_S = 180.0


def _unavailable(why: str) -> None:
    """Skip where Docker cannot run; under CI=true (which always has it) that is a failure."""
    if os.environ.get("CI") == "true":
        pytest.fail(f"{why} (CI=true: the compose bench must run)")
    pytest.skip(why)


@pytest.fixture(scope="session")
def docker_engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A Docker engine that answers, started here when none was running."""
    install_tools()
    started: subprocess.Popen[bytes] | None = None
    if not engine_answers():
        log_path = tmp_path_factory.mktemp("dockerd") / "dockerd.log"
        if os.geteuid() != 0:
            _unavailable("no Docker engine can run here: none is running and dockerd needs root")
        with open(log_path, "wb") as log:
            started = subprocess.Popen(
                ["dockerd"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        deadline = time.monotonic() + 90
        while not engine_answers():
            if started.poll() is not None or time.monotonic() > deadline:
                text = log_path.read_text(errors="replace")
                if started.poll() is None:
                    started.terminate()
                    started.wait(30)
                _unavailable(f"no Docker engine can run here: dockerd did not start:\n{tail(text, 8)}")
            time.sleep(1)
    try:
        yield
    finally:
        if started is not None and started.poll() is None:
            started.terminate()
            try:
                started.wait(60)
            except subprocess.TimeoutExpired:
                started.kill()
                started.wait(30)


@pytest.fixture(scope="module")
def bench(docker_engine: None, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    """Build the image (first time: base image and wheelhouse too), ``up -d``, ``down -v`` after."""
    import docker

    env = clean_env()
    cmd = compose_command()
    env["COMPOSE"] = " ".join(cmd)
    t0 = time.monotonic()
    log = tmp_path_factory.mktemp("compose") / "build.log"
    try:
        res = run_cmd(["bash", str(ROOT / "deploy" / "build.sh")], BUILD_TIMEOUT_S, env=env, cwd=ROOT)
    except subprocess.TimeoutExpired:
        pytest.fail(f"deploy/build.sh took longer than {BUILD_TIMEOUT_S:.0f} s")
    log.write_text(res.stdout + res.stderr)
    assert res.returncode == 0, f"deploy/build.sh failed (log {log}):\n{tail(res.stdout + res.stderr)}"
    b = Bench(
        project=f"edgerecon-test-{os.getpid()}",
        compose_cmd=cmd,
        env=env,
        client=docker.from_env(timeout=120),
    )
    b.timings_s["build"] = time.monotonic() - t0
    t1 = time.monotonic()
    try:
        b.compose("up", "-d", timeout_s=UP_TIMEOUT_S)
        b.timings_s["up"] = time.monotonic() - t1
        yield b
    finally:
        print(f"\ncompose bench timings (s): { {k: round(v, 1) for k, v in b.timings_s.items()} }")
        print(b.logs(15))
        b.compose("down", "-v", "--remove-orphans", "--timeout", "20", timeout_s=DOWN_TIMEOUT_S, check=False)
        b.client.close()
