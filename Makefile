# Two commands from a fresh clone: `make run` and `make test`. Each creates .venv on first use,
# installs what it needs, then does its job; later runs skip the install while pyproject.toml
# is unchanged.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
DEV    := $(VENV)/.installed-dev

.PHONY: run test check lint typecheck unit browser image image-test bench bench-geometry bench-pose bench-pipeline bench-mapping bench-load bench-int8 bench-venue bench-trust bench-session bench-session-limits recipe proto demo-models wrk clean

$(DEV): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev,synth,train,sfm]'
	@echo "compiling the pose kernels once (numba caches them; 1-2 min on 2 cores)"
	$(BIN)/python -c "from service.pose.estimate import warm_up; print(f'compiled in {warm_up():.0f} s')"
	@touch $@

## run: serve the bundled scenes: REST on 127.0.0.1:8000, gRPC on 127.0.0.1:50051
## (make run HOST=0.0.0.0 PORT=8080 GRPC_PORT=50052 SCENES=my_scenes to change them)
HOST      ?= 127.0.0.1
PORT      ?= 8000
GRPC_PORT ?= 50051
SCENES    ?= scene_maps
run: $(DEV)
	$(BIN)/reloc serve --scenes $(SCENES) --host $(HOST) --port $(PORT) --grpc-port $(GRPC_PORT)

## demo-models: the demo scene's default models from nothing (render, map, train, evaluate,
## install into models/demo/ and scene_maps/demo.json); resumable; the trainings take ~40 min here
demo-models: $(DEV)
	$(BIN)/reloc train demo --work data/demo --install .

## image: the serving image reloc:latest (docker, else buildah); BASE_IMAGE=... to change the base
IMAGE      ?= reloc:latest
BASE_IMAGE ?= python:3.11-slim
CA_BUNDLE  ?= $(shell python3 -c "import ssl; print(ssl.get_default_verify_paths().cafile)")
image:
	@if docker info >/dev/null 2>&1; then \
		docker build --build-arg BASE_IMAGE=$(BASE_IMAGE) -t $(IMAGE) . ; \
	else \
		buildah --storage-driver vfs bud --isolation chroot --layers=false \
			--build-arg BASE_IMAGE=$(BASE_IMAGE) -v $(CA_BUNDLE):$(CA_BUNDLE):ro \
			-t $(IMAGE) . ; \
	fi

## image-test: run the image, post the bundled sample frame, check the pose
image-test:
	IMAGE=$(IMAGE) python3 deploy/image_test.py

## proto: regenerate the gRPC stubs in service/api/grpc/_generated from proto/
proto: $(DEV)
	$(BIN)/python -m grpc_tools.protoc -Iservice/api/grpc/_generated=proto --python_out=. \
		--pyi_out=. --grpc_python_out=. proto/reloc/v1/relocalizer.proto

## test: lint, type-check and the whole test suite
test: lint typecheck unit

## check: the inner loop (~1 min): lint, types and the fast tier (every test not marked slow)
check: lint typecheck
	$(BIN)/pytest -q -m "not slow"

lint: $(DEV)
	$(BIN)/ruff check .

typecheck: $(DEV)
	$(BIN)/mypy

unit: $(DEV) browser wrk
	$(BIN)/pytest

## browser: Debian's chromium + chromium-driver for the demo page's test (apt-get, as root)
browser:
	@command -v chromedriver >/dev/null || { [ "$$(id -u)" = 0 ] && \
		apt-get update -qq && apt-get install -y -qq chromium chromium-driver >/dev/null; } || \
		echo "chromium-driver missing and not root: the demo page test will be skipped"

## wrk: the C load generator of bench-load's wrk points (apt-get, as root)
wrk:
	@command -v wrk >/dev/null || { [ "$$(id -u)" = 0 ] && \
		apt-get update -qq && apt-get install -y -qq wrk >/dev/null; } || \
		echo "wrk missing and not root: the wrk load test will be skipped"

## bench-geometry: IoU and projection throughput -> bench/results/geometry.{md,json}
bench-geometry: $(DEV)
	$(BIN)/python -m bench.geometry

## bench-pose: pose accuracy vs noise/outliers and time per frame -> bench/results/pose.{md,json}
bench-pose: $(DEV)
	$(BIN)/python -m bench.pose

## bench-pipeline: the image pipeline per step, threads, batching, memory, FLOPs vs the previous models -> bench/results/pipeline.{md,json}
bench-pipeline: $(DEV)
	$(BIN)/python -m bench.pipeline --previous 5b411eb

## bench-mapping: ellipsoid fits on rendered mesh objects vs their meshes (~10 min) -> bench/results/mapping.{md,json}
bench-mapping: $(DEV)
	$(BIN)/python -m bench.mapping

## bench-load: locust and wrk against a real server, 1-32 users, REST / gRPC / stream -> bench/results/load.{md,json}
bench-load: $(DEV) wrk
	$(BIN)/python -m bench.load --overload --against 720bf95 --scaled 2

## bench-int8: float vs INT8 demo models, accuracy by reloc eval (~3 min) -> bench/results/int8.{md,json}
bench-int8: $(DEV)
	$(BIN)/python -m bench.int8

## bench-venue: a 1000-object venue with and without a location prior (~1 min) -> bench/results/venue.{md,json}
bench-venue: $(DEV)
	$(BIN)/python -m bench.venue

## recipe: the bring-your-own-scene recipe as docs/bring-your-own-scene.md writes it, on
## rendered stand-in photos with the default settings (~45 min) -> bench/results/recipe.{md,json}
recipe: $(DEV)
	$(BIN)/python -m bench.recipe

## bench-trust: wrong answers to hostile inputs, right answers to genuine ones -> bench/results/trust.{md,json}
bench-trust: $(DEV)
	$(BIN)/python -m bench.trust

## bench-session: AR sessions (several frames, one alignment) beside single frames -> bench/results/session.{md,json}
bench-session: $(DEV)
	$(BIN)/python -m bench.session

## bench-session-limits: AR sessions' right / wrong under each pair of spread limits, many seeds -> bench/results/session_limits.{md,json}
bench-session-limits: $(DEV)
	$(BIN)/python -m bench.session_limits

bench: bench-geometry bench-pose bench-pipeline bench-mapping bench-venue bench-trust bench-session bench-session-limits

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis
