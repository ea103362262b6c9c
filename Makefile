# The two commands: `make demo` (collect -> train -> evaluate PocketDP3 on MetaWorld, CPU, no Hub)
# and `make test`. Both create the Python 3.12 environment they need on first use.
VENV ?= .venv
BIN := $(VENV)/bin
TASK ?= button-press-topdown-v3
OUT ?= outputs/demo

export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1
export WANDB_MODE ?= disabled

.PHONY: demo test lint venv clean-demo

venv:
	@tools/bootstrap_venv.sh $(VENV)

demo: venv
	@PATH="$(abspath $(BIN)):$$PATH" TASK=$(TASK) OUT=$(OUT) examples/demo.sh

test: venv
	$(BIN)/python -m pytest -q tests

lint: venv
	$(BIN)/ruff check src tests benchmarks examples

clean-demo:
	rm -rf $(OUT)
