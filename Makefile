# The two commands: `make demo` (collect -> train -> evaluate PocketDP3 on MetaWorld, CPU, no Hub;
# `make demo TASK=adroit-door` does the same on Adroit door, also adroit-hammer and adroit-pen)
# and `make test`. Both create the Python 3.12 environment they need on first use, with the newest LeRobot
# pyproject.toml allows. `make test-oldest` runs the plugin's core tests on the oldest one, in its own environment.
VENV ?= .venv
BIN := $(VENV)/bin
TASK ?= button-press-topdown-v3
OUT ?= outputs/demo

export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1
export WANDB_MODE ?= disabled

.PHONY: demo test test-oldest lint venv clean-demo bench bench-success gpu-check

venv:
	@tools/bootstrap_venv.sh $(VENV)

demo: venv
	@PATH="$(abspath $(BIN)):$$PATH" TASK=$(TASK) OUT=$(OUT) examples/demo.sh

# Two pytest workers, one test file each at a time (a file's fixtures are built once): most tests wait on
# lerobot-train / lerobot-eval subprocesses that start single-threaded, so two overlap well even on 2 cores.
# TEST_WORKERS=0 runs in one process; the slowest tests are listed at the end.
TEST_WORKERS ?= 2
PYTEST_FLAGS = -q --durations=15 $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

test: venv
	$(BIN)/python -m pytest $(PYTEST_FLAGS) tests

# The oldest supported LeRobot: config, policy, processors and the Hub, both env types, lerobot-train with
# evaluation and lerobot-eval (MetaWorld, Adroit, depth).
OLDEST_VENV ?= .venv-oldest
OLDEST_LEROBOT ?= lerobot==0.6.1
CORE_TESTS ?= tests/test_configuration.py tests/test_recipes.py tests/test_modeling.py tests/test_processor.py tests/test_compat.py \
	tests/integration/test_train_cli.py tests/envs/test_metaworld.py tests/envs/test_adroit.py \
	tests/envs/test_metaworld_eval.py tests/envs/test_metaworld_depth.py
test-oldest:
	@tools/bootstrap_venv.sh $(OLDEST_VENV) "$(OLDEST_LEROBOT)"
	$(OLDEST_VENV)/bin/python -m pytest $(PYTEST_FLAGS) $(CORE_TESTS)

# Speed and size, each against its baseline in the same run (about 30 min on 2 CPU cores; DEVICE=cuda on a GPU).
DEVICE ?= cpu
bench: venv
	$(BIN)/python -m benchmarks.params --device $(DEVICE)
	$(BIN)/python -m benchmarks.latency --device $(DEVICE)
	$(BIN)/python -m benchmarks.train_throughput --device $(DEVICE)
	$(BIN)/python -m benchmarks.dataloading --device $(DEVICE)
	$(BIN)/python -m benchmarks.speed --device $(DEVICE)
	$(BIN)/python -m benchmarks.depth_latency --device $(DEVICE)

# Success side by side as run on the CPU (hours; resumable, reuses finished runs in outputs/bench_success).
bench-success: venv
	@PATH="$(abspath $(BIN)):$$PATH" PYTHON=$(abspath $(BIN))/python benchmarks/success_cpu.sh
	$(BIN)/python -m benchmarks.plot_success

lint: venv
	$(BIN)/ruff check src tests benchmarks examples tools
	$(BIN)/ruff format --check src tests benchmarks examples tools

clean-demo:
	rm -rf $(OUT)

# The GPU check (exactness on CUDA, training throughput beside DiffusionPolicy, batch-1 latency): under 8 minutes on
# one H100, one results file in benchmarks/results. Without a GPU the test suite runs it with --device cpu --dry-run.
gpu-check: venv
	$(BIN)/python -m benchmarks.gpu_check --device cuda
