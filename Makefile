# Every target creates .venv on first use; `make test` is what CI runs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test lint typecheck pytest serve venv clean bench ci-deps scale-demo default-model model-bench soak overload

$(STAMP): pyproject.toml ros/pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[train,dev]'
	# The ROS 2 adapter (tests/test_ros_*.py); its dependencies (grasp_client, rosbags, tqdm) are above.
	$(BIN)/python -m pip install -q --no-deps -e ./ros
	touch $(STAMP)

venv: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy service training export client ros

pytest: $(STAMP) ci-deps
	$(BIN)/pytest

test: lint typecheck pytest

# System packages the tests need (nginx, envsubst, docker-compose from Debian); skips what is there.
ci-deps:
	bash scripts/ci-deps.sh

# Two grasp-serve replicas behind nginx (deploy/nginx/grasp.conf.template), load over HTTP and gRPC,
# one replica killed mid-test. SCALE_DEMO_ARGS e.g. --duration 10 --concurrency 8 --json out/scale.json
scale-demo: $(STAMP) ci-deps
	$(BIN)/python deploy/scale_demo.py $(SCALE_DEMO_ARGS)

# The service alone, as it is deployed: `pip install .` (no extras, so no torch) in its own virtualenv,
# reinstalled when the package's files change; the check below fails the target if torch got in.
SERVE_VENV := .venv-serve
SERVE_STAMP := $(SERVE_VENV)/.installed
SERVE_SRC := pyproject.toml $(shell find service client/grasp_client -type f -not -path '*/__pycache__/*' 2>/dev/null)

$(SERVE_STAMP): $(SERVE_SRC)
	test -x $(SERVE_VENV)/bin/python || $(PY) -m venv $(SERVE_VENV)
	$(SERVE_VENV)/bin/python -m pip install -q --upgrade pip
	$(SERVE_VENV)/bin/python -m pip install -q .
	$(SERVE_VENV)/bin/python -c "import importlib.util as u, sys; sys.exit('torch is in $(SERVE_VENV)' if u.find_spec('torch') else 0)"
	touch $(SERVE_STAMP)

# The runtime image's allocator where it is installed (jemalloc: docs/reliability.md, "Allocator"; Debian and
# Ubuntu: apt-get install libjemalloc2), else glibc's with MALLOC_ARENA_MAX=2; JEMALLOC= forces glibc's.
JEMALLOC ?= $(firstword $(wildcard /usr/local/lib/libjemalloc.so.2 /usr/lib/x86_64-linux-gnu/libjemalloc.so.2 \
	/usr/lib/aarch64-linux-gnu/libjemalloc.so.2 /usr/lib64/libjemalloc.so.2))
ALLOCATOR_ENV = $(if $(JEMALLOC),LD_PRELOAD=$(JEMALLOC) MALLOC_CONF=background_thread:true,MALLOC_ARENA_MAX=$${MALLOC_ARENA_MAX:-2})
SOAK_ALLOCATOR = $(if $(JEMALLOC),--jemalloc $(JEMALLOC))

serve: $(SERVE_STAMP)
	$(ALLOCATOR_ENV) $(SERVE_VENV)/bin/grasp-serve $(SERVE_ARGS)

bench: $(STAMP)
	$(BIN)/python -m bench.preprocess_bench

# Rebuilds service/models/default.onnx + default.json from scratch (export/default_model.py; log in runs/).
default-model: $(STAMP)
	mkdir -p runs
	bash -o pipefail -c 'nice -n 10 $(BIN)/python -m export.default_model $(DEFAULT_MODEL_ARGS) 2>&1 | tee runs/default-model.log'

# fp32 vs int8 speed and held-out accuracy (docs/models.md).
model-bench: $(STAMP)
	$(BIN)/python -m bench.model_bench $(MODEL_BENCH_ARGS)

# docs/reliability.md: 10 min at ~70% of measured capacity (HTTP, gRPC unary and streams, cancelled streams,
# mid-request disconnects); prints requests, RSS slope, fds and threads. CI runs 60 s (tests/service/test_soak.py).
soak: $(STAMP)
	$(BIN)/python -m bench.soak soak --duration $(or $(SOAK_DURATION),600) $(SOAK_ALLOCATOR) $(SOAK_ARGS)

# Open loop at ~2x measured capacity, then recovery (CI: tests/service/test_overload.py, 30 s, at 1.5x).
overload: $(STAMP)
	$(BIN)/python -m bench.soak overload --duration $(or $(OVERLOAD_DURATION),30) $(SOAK_ALLOCATOR) $(OVERLOAD_ARGS)

clean:
	rm -rf $(VENV) $(SERVE_VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
