# Serving image: REST + gRPC with the bundled scenes and the demo's ONNX models.
# No torch, no training code (the `reloc train` plugin is simply absent).
# Build: docker build -t reloc .   Run: docker run -p 8000:8000 reloc
FROM python:3.11-slim AS runtime

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    RELOC_SCENES_DIR=/app/scene_maps RELOC_HOST=0.0.0.0 RELOC_PORT=8000 RELOC_GRPC_PORT=50051
WORKDIR /app

# Dependencies and package first (cached while the sources below change).
COPY pyproject.toml README.md ./
COPY service ./service
RUN pip install . && pip check

COPY scene_maps ./scene_maps
COPY models ./models
# The frame the demo page (GET /demo) sends when no file is chosen.
COPY examples/demo_frame.jpg ./examples/demo_frame.jpg
ENV RELOC_DEMO_SAMPLE=/app/examples/demo_frame.jpg
RUN useradd --create-home --uid 10001 reloc && mkdir -p /app/.numba-cache \
    && chown reloc /app/.numba-cache
USER reloc
# The pose kernels are compiled here, once (~1 min), into a cache the server loads at start
# (numba recompiles only if the host's CPU model differs from the build machine's). The cache
# is keyed by source path: -P imports the installed package, as `reloc serve` does, not the
# copy in the working directory.
ENV NUMBA_CACHE_DIR=/app/.numba-cache
RUN python -P -c "from service.pose.estimate import warm_up; print(f'pose kernels compiled in {warm_up():.0f} s')"
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s CMD python -c "import urllib.request, sys; urllib.request.urlopen('http://127.0.0.1:8000/health/ready'); sys.exit(0)"
CMD ["reloc", "serve"]
