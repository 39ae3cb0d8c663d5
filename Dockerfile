# Serving image: REST (8000) + gRPC (50051) with the bundled scenes and the demo's ONNX models.
# No torch, no training code, no build tools or caches in the final stage.
#   make image        (docker, else buildah)      make image-test   (run it, post the sample)
#   docker build --build-arg BASE_IMAGE=python:3.11-slim -t reloc:latest .
# BASE_IMAGE needs python3 (3.11+) with venv on PATH; docs/deployment.md says how the image
# was built here, without a registry.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
COPY pyproject.toml README.md ./
COPY service ./service
RUN pip install --no-compile . && pip check \
    && pip uninstall --yes pip setuptools wheel \
    && find /opt/venv -depth \( -name __pycache__ -o -name tests -path "*/site-packages/*/tests" \) \
       -prune -exec rm -rf {} +
# The pose kernels, compiled once (~1 min) against the installed package, at the path the
# runtime stage uses (numba keys its cache by source path; -P: not the copy in /src).
RUN NUMBA_CACHE_DIR=/opt/numba-cache python -P -c \
    "from service.pose.estimate import warm_up; print(f'pose kernels compiled in {warm_up():.0f} s')"

FROM ${BASE_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    RELOC_SCENES_DIR=/app/scene_maps RELOC_HOST=0.0.0.0 RELOC_PORT=8000 RELOC_GRPC_PORT=50051 \
    RELOC_DEMO_SAMPLE=/app/examples/demo_frame.jpg NUMBA_CACHE_DIR=/app/.numba-cache
WORKDIR /app
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=10001:10001 /opt/numba-cache /app/.numba-cache
COPY scene_maps ./scene_maps
COPY models ./models
COPY examples/demo_frame.jpg ./examples/demo_frame.jpg
USER 10001:10001
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health/ready')"]
CMD ["reloc", "serve"]
