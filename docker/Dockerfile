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
WORKDIR /app

# Installed editable: the service finds alembic/ and configs/ next to its sources.
COPY pyproject.toml README.md alembic.ini ./
COPY relight ./relight
COPY configs ./configs
COPY alembic ./alembic
RUN pip install -e . && mkdir -p /data && chown relight /data

USER relight
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["relight", "serve", "--host", "0.0.0.0", "--port", "8000", "--data", "/data"]
