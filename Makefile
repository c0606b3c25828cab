# Two set-up commands (README): `make repro` and `make test`. Both bootstrap .venv on first use.
PY      := .venv/bin/python
PROFILE ?= default
STAMP   := .venv/.installed
# stage commands run `python`: the venv's, also when the venv is not activated
export PATH := $(CURDIR)/.venv/bin:$(PATH)

.PHONY: repro test ui baseline bench clean-venv sysdeps

# open3d (lidar files, render stage) loads the system library libusb-1.0. Installed here with apt-get
# when it is missing and we may (root, Debian/Ubuntu); otherwise stop at once with the command to run.
LIBUSB_APT := apt-get update -qq && apt-get install -y -qq libusb-1.0-0
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing the system library libusb-1.0-0 (open3d needs it): $(LIBUSB_APT)"; \
	    ( $(LIBUSB_APT) ) >/dev/null || { echo "apt-get failed; run: sudo sh -c '$(LIBUSB_APT)'"; exit 1; }; \
	  else \
	    echo "open3d needs the system library libusb-1.0 (libusb-1.0.so.0), which is missing. Run:"; \
	    echo "  sudo sh -c '$(LIBUSB_APT)'   (Debian/Ubuntu; other systems: their libusb-1.0 package)"; \
	    exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml
	test -x $(PY) || python3.11 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

# dvc repro on the embedded default, or `make repro PROFILE=mini`: a DVC experiment in the
# workspace with the overrides of profiles/mini.yaml (params.yaml then holds them; see README).
# `dvc repro` saves outputs into the cache by copying; the relink makes the workspace files
# hardlinks into the cache (cache.type in .dvc/config) so nothing is stored twice.
repro: sysdeps $(STAMP)
ifeq ($(PROFILE),default)
	dvc repro
else
	dvc exp run $$($(PY) -m pvi.profiles $(PROFILE) --set-args)
endif
	dvc checkout --relink -q

# pytest-xdist, one worker per core (TEST_WORKERS=1: serial); one worker runs the mini `dvc repro` while the
# others run the rest, then every worker runs mini-run tests on its own copy of it (tests/conftest.py, docs/performance.md#tests-make-test).
TEST_WORKERS ?= auto
test: sysdeps $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup tests

# MLflow UI on 127.0.0.1 over the local store (or MLFLOW_TRACKING_URI when set).
ui: $(STAMP)
	.venv/bin/mlflow ui --host 127.0.0.1 --port $${PORT:-5000} \
	  --backend-store-uri $${MLFLOW_TRACKING_URI:-sqlite:///mlflow.db} --default-artifact-root ./mlartifacts

# CI regression check baseline: the mini profile in a temporary copy -> tests/regression/mini_baseline.json
# (prints the diff against the previous one; README "Regression check").
baseline: $(STAMP)
	$(PY) tests/regression/make_baseline.py

bench: $(STAMP)
	$(PY) bench/data_pipeline.py
	$(PY) bench/ingest_nuscenes.py
