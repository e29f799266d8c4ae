# The one edgerecon image: router, edge, cloud and scheduler are `edgerecon serve <role>`.
#
# Built offline from the build context deploy/ (see deploy/build.sh): wheelhouse/ holds every
# dependency's wheel (deploy/wheelhouse.sh), dist/ the project's own wheel, so pip never touches
# the network. docker-compose.yml and deploy/build.sh pass BASE_IMAGE=edgerecon-base:bookworm,
# which deploy/base-image.sh builds from Debian packages (no registry needed); a bare
# `docker build` defaults to the official Python image, which needs a registry.
ARG BASE_IMAGE=python:3.11-slim

# ---- deps: a virtualenv with the wheelhouse installed (wheels stay out of the final image)
FROM ${BASE_IMAGE} AS deps
COPY wheelhouse/ /wheels/
RUN python3 -m venv /opt/edgerecon \
 && /opt/edgerecon/bin/pip install --no-index --find-links /wheels --no-cache-dir \
      --disable-pip-version-check -q -r /wheels/requirements.txt -c /wheels/constraints.txt

# ---- the service image
FROM ${BASE_IMAGE}
ENV PATH=/opt/edgerecon/bin:$PATH \
    VIRTUAL_ENV=/opt/edgerecon \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OPENBLAS_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/opt/edgerecon/numba-cache \
    LANG=C.UTF-8

# Open3D's CPU wheel links against these system libraries; install whichever the base lacks
# (the local base has them all, so this needs no network there).
RUN set -eu; missing=""; \
    for pair in libusb-1.0.so.0:libusb-1.0-0 libGL.so.1:libgl1 libEGL.so.1:libegl1 \
                libX11.so.6:libx11-6 libudev.so.1:libudev1 libidn2.so.0:libidn2-0; do \
      ldconfig -p | grep -q "${pair%%:*}" || missing="$missing ${pair#*:}"; \
    done; \
    if [ -n "$missing" ]; then \
      echo "installing$missing"; \
      apt-get update -qq && apt-get install -y -qq --no-install-recommends $missing \
      && rm -rf /var/lib/apt/lists/*; \
    fi

# A fixed non-root uid, so files in volumes have one owner whichever container wrote them.
RUN groupadd --system --gid 10001 edgerecon \
 && useradd --system --uid 10001 --gid edgerecon --home-dir /home/edgerecon --create-home \
      --shell /usr/sbin/nologin edgerecon \
 && mkdir -p /data/scene /data/cloud \
 && chown -R edgerecon:edgerecon /data

COPY --from=deps /opt/edgerecon /opt/edgerecon
# The cloud's compiled fusion kernels (numba) are compiled here, once, into NUMBA_CACHE_DIR
# (the service's user may write it: numba refuses a cache it cannot write to).
COPY dist/ /tmp/build/dist/
COPY healthcheck.py render_scene.py /tmp/build/
RUN pip install --no-index --no-deps --no-cache-dir --disable-pip-version-check -q /tmp/build/dist/edgerecon-*.whl \
 && install -m 0755 /tmp/build/healthcheck.py /usr/local/bin/edgerecon-healthcheck \
 && install -m 0755 /tmp/build/render_scene.py /usr/local/bin/edgerecon-render-scene \
 && rm -rf /tmp/build \
 && python -c "import open3d, cv2, zenoh, zenoh_cli, services.cli" \
 && python -c "from cloud_node import kernels; assert kernels.usable(), 'numba kernels unusable'" \
 && chown -R edgerecon:edgerecon "$NUMBA_CACHE_DIR"

USER edgerecon
WORKDIR /data
# Asks the node's own status queryable over Zenoh (role and id read from PID 1's command line).
HEALTHCHECK --interval=10s --timeout=8s --start-period=20s --retries=3 CMD ["edgerecon-healthcheck"]
ENTRYPOINT ["edgerecon", "serve"]
CMD ["--help"]
