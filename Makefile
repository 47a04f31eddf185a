# The two commands a fresh clone needs: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench extension egl clean

$(STAMP): requirements.txt pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (bpy 5.0.1 needs Python 3.11)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

# Mesa's EGL (llvmpipe) lets the GPU backend run on machines without a GPU.
egl:
	@if ! ldconfig -p | grep -q libEGL_mesa; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing Mesa EGL (libegl-mesa0, libgl1-mesa-dri)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null; \
	  else echo "warning: Mesa EGL is missing; the GPU backend will fall back to the CPU"; fi; \
	fi

demo: $(STAMP) egl
	$(PY) -m detp_bake demo --out out

test: $(STAMP) egl
	$(PY) -m pytest -q tests

bench: $(STAMP) egl
	$(PY) bench/seed_table.py

clean:
	rm -rf $(VENV) out dist build *.egg-info
