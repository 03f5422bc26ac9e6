# The console's server: `exoworlds serve --host 0.0.0.0`, data on a volume, non-root.
# The rig process asks for SCHED_FIFO (priority 80) and locked memory; a container gets
# them only when run with
#   docker run --cap-add SYS_NICE --ulimit rtprio=99 --ulimit memlock=-1 -p 8000:8000 ...
# Without them it runs at normal priority, says so in its log and in GET /api/health
# (rig.scheduler "SCHED_OTHER"), and its deadlines may slip on a busy host.
# The numba kernels' cache goes to /tmp: the installed package is not writable by the
# service user, who has no home either. The rig's tick kernel is compiled into it at
# build time, so a container's first start does not spend 15 s compiling.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    EXOWORLDS_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /opt/exoworlds
# Metadata first, so editing the code does not invalidate the dependency layer's cache.
COPY pyproject.toml README.md ./
COPY exo_core ./exo_core
COPY app ./app
RUN pip install . \
    && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin exoworlds \
    && mkdir /data \
    && chown exoworlds /data \
    && python -c "from exo_core.rig.rig import Rig; Rig(); from app.server.rig_process.heartbeat import compile_loop; compile_loop()" \
    && chown -R exoworlds /tmp/numba-cache

USER exoworlds
VOLUME /data
# The API, the console and the 3D viewer (at /viewer/): one port.
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=2)"

CMD ["exoworlds", "serve", "--host", "0.0.0.0"]
