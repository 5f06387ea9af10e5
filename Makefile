# ZVeC: `make demo` and `make test` work on a fresh clone (they set up .venv first).
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.zvec-installed
EXTRAS := dev,sam3,genpc
DEMO   := demo_out

.PHONY: setup sysdeps test demo clean deploy mutation

setup: $(STAMP)

# open3d's wheel links libusb-1.0 (Debian package libusb-1.0-0).
sysdeps:
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; \
	  else echo "open3d needs libusb-1.0: run 'sudo apt-get install libusb-1.0-0'" >&2; exit 1; fi; \
	fi

# torch first, pinned (constraints.txt is the one place for pins): an unpinned torch
# pulls several GB; then the project with its extras.
$(STAMP): pyproject.toml constraints.txt | sysdeps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -c constraints.txt torch torchvision
	$(BIN)/pip install -q -c constraints.txt -e '.[$(EXTRAS)]'
	touch $@

test: setup
	$(BIN)/python -m pytest

# Mutation scores of the modules that carry the data contracts (slow: about 2 h here; not in CI).
mutation: setup
	$(BIN)/python -m benchmarks.mutation

# Synthesises the sample garage, runs the scan flow on it, scores it; open demo_out/run/report.html.
demo: setup
	$(BIN)/zvec demo --out $(DEMO)

clean:
	rm -rf $(DEMO) .pytest_cache

# Register the deployments with the Prefect server in PREFECT_API_URL (work pools cpu, gpu).
deploy: setup
	-$(BIN)/prefect work-pool create cpu --type process
	-$(BIN)/prefect work-pool create gpu --type process
	$(BIN)/prefect work-pool set-concurrency-limit gpu 1
	$(BIN)/prefect --no-prompt deploy --all --prefect-file deployments/prefect.yaml
