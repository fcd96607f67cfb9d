# The README's two commands. Each builds .venv from nothing when it is missing.
#   make demo   build the venv, make the simulated sample maps if missing, start the dashboard
#   make test   build the venv, install the apt packages the tests need, run the test suite

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# apt packages: Chromium for the browser tests and plotly/kaleido figures, libusb for open3d.
APT_PKGS := chromium libusb-1.0-0 libgomp1
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export HF_HUB_DISABLE_TELEMETRY := 1

.PHONY: demo test venv apt samples bench clean

venv: $(STAMP)

# torch==2.13.0 (the local CPU wheel) goes in first, so nothing later can pull a newer CUDA build.
$(STAMP): pyproject.toml
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -qq --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -qq --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

apt:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing apt packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	fi

samples: $(STAMP)
	@[ -f sample_maps/manifest.json ] || $(VENV)/bin/lsm samples --out sample_maps

demo: $(STAMP) apt samples
	$(VENV)/bin/lsm serve sample_maps --host 127.0.0.1 --port 8000

test: $(STAMP) apt
	$(PY) -m pytest -q -rs

bench: $(STAMP)
	for b in bench/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) sample_maps/*.lsm.h5 sample_maps/manifest.json tests/artifacts
