# Two commands do everything on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# pytest's worker processes (pytest-xdist): the suite's tests are mostly one core each, so
# two workers halve its time on CI's 2 cores. TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= 2
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: demo test lint bench halmstad filter-bench browser clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch and torchvision first, the pair this machine keeps on disk: an unpinned torch
	# would download a multi-GB build, and PyPI's torchvision does not load beside the
	# CPU-only torch 2.13.0 (Ultralytics, for the yolo expert's test, needs torchvision).
	$(PY) -m pip install -q 'torch==2.14.1' 'torchvision==0.29.1'
	$(PY) -m pip install -q -e '.[test]'
	# Ultralytics without its opencv-python requirement, which would shadow the contrib
	# build's cv2 (the test extra lists what it imports).
	$(PY) -m pip install -q --no-deps 'ultralytics>=8.3'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

# Debian's chromium for the report's browser test (Playwright drives it: no browser download).
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	if command -v apt-get >/dev/null 2>&1; then \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		( $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q chromium ) \
		|| echo "WARNING: chromium did not install; the report's browser test will be skipped"; \
	else echo "no apt-get: install Chromium yourself, or the browser test is skipped"; fi

demo: $(STAMP)
	$(VENV)/bin/skytrace demo --out demo_out

test: $(STAMP) browser
	$(VENV)/bin/ruff check skytrace tests benchmarks
	$(VENV)/bin/ruff format --check skytrace tests benchmarks
	$(VENV)/bin/mypy
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(PY) benchmarks/label_throughput.py

halmstad: $(STAMP)
	$(PY) benchmarks/halmstad.py

filter-bench: $(STAMP)
	$(PY) benchmarks/acquire_filter.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
