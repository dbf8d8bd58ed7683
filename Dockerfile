# The cell controller service image, installed from the pinned lock file (constraints.txt).
#
#   docker build -t cell-controller .                    # the ordinary way, from PyPI
#   make image                                           # offline: docker/build-image.sh
#
# `make image` builds FROM a debootstrap of Debian bookworm and installs the Python packages
# from a wheelhouse (docker/wheels/) with --no-index; the ordinary build leaves the
# wheelhouse empty and installs from the index. Both work with BuildKit and the classic
# builder.
ARG BASE=python:3.11-slim-bookworm

# ---- build: a venv with the project and its pinned dependencies -------------------------
FROM ${BASE} AS build
# "--no-index" installs only from docker/wheels/ (make image); empty: PyPI as well
ARG PIP_INDEX=""
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/venv
WORKDIR /src
COPY docker/wheels/ /tmp/wheels/
# the dependencies first, in a layer of their own: a change to the sources alone reinstalls
# only the project; every version comes from the lock file (-c constraints.txt)
COPY pyproject.toml constraints.txt ./
RUN python3 -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'], sep='\n')" >requirements.txt \
    && /opt/venv/bin/pip install --quiet ${PIP_INDEX} --find-links /tmp/wheels \
        -c constraints.txt -r requirements.txt
COPY README.md ./
COPY cell ./cell
COPY drivers ./drivers
COPY api ./api
COPY tasks ./tasks
# the console script `cell` is tools.cli:main
COPY tools ./tools
RUN /opt/venv/bin/pip install --quiet ${PIP_INDEX} --find-links /tmp/wheels --no-deps \
        -c constraints.txt . \
    && /opt/venv/bin/pip check \
    && /opt/venv/bin/cell --help >/dev/null

# ---- runtime: the venv and a non-root user ----------------------------------------------
FROM ${BASE}
# No apt-get: OpenCV's headless wheel and pybullet's bundle every library they load beyond
# libc and libstdc++ (checked in the image: neither libGL nor GLib is mapped).
RUN groupadd --system --gid 10001 cell \
    && useradd --system --uid 10001 --gid cell --create-home --home-dir /home/cell cell \
    && mkdir -p /srv/cell/var \
    && chown -R cell:cell /srv/cell
COPY --from=build /opt/venv /opt/venv

ENV PATH=/opt/venv/bin:$PATH PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    CELL_API_HOST=0.0.0.0 CELL_API_PORT=8000
# store.path (var/cell.db) and api.token_file (var/api-token) are relative to here, so the
# volume keeps the calibration, the targets, the jobs and the generated token; mount a
# config file anywhere (e.g. /etc/cell/cell.yaml) and pass `serve --config` that path
WORKDIR /srv/cell
VOLUME ["/srv/cell/var"]
# numeric, so a runtime that checks for a non-root user (runAsNonRoot) can tell
USER 10001:10001
# Inside a container the API listens beyond loopback on purpose: a token is always
# required (CELL_API_TOKEN, or one generated into var/api-token, mode 0600). Publish the
# port with care, e.g. `-p 127.0.0.1:8000:8000`.
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/health' % os.environ.get('CELL_API_PORT', '8000'), timeout=2)"]
ENTRYPOINT ["cell"]
CMD ["serve"]
