# The relight image: the REST API (`relight serve`) and, with another command, a Dask
# scheduler or worker (compose.yaml runs all three from this one image).
# Build from the repository root:   docker build -f docker/Dockerfile -t relight .
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Open3D needs libusb and libgomp; OpenCV headless and OpenImageIO need libglib/libGL stubs.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 relight
WORKDIR /src

# Installed as a wheel (not editable), its dependencies at the tested versions of the lock
# (as constraints: the runtime set, without the dev extras), then the sources removed: the
# package carries what it reads at run time (the job store's migrations,
# relight/service/migrations/).
COPY pyproject.toml README.md requirements.lock requirements-build.lock ./
COPY relight ./relight
RUN pip install -c requirements.lock pip \
    && pip install -c requirements.lock --build-constraint requirements-build.lock . \
    && cd / && rm -rf /src && mkdir -p /data && chown relight /data
WORKDIR /home/relight

USER relight
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["relight", "serve", "--host", "0.0.0.0", "--port", "8000", "--data", "/data"]
