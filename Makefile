# The two commands a fresh clone needs: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench wheels extension validate egl clean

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
	$(PY) bench/speed_accuracy.py

# The extension zip: dist/detp_bake-<version>.zip, built and validated with Blender's own extension CLI
# (bl_pkg/cli/blender_ext.py, shipped in the bpy wheel). Wheels of the dependencies for each platform in
# blender_manifest.toml go in wheels/ (not in git; numpy is not bundled: Blender ships it).
# Without a venv here: make extension PY=/path/to/python (a Python 3.11 with bpy 5.0.1).
WHEEL_PKGS      := moderngl==5.13.0 glcontext==3.1.0 embreex==4.4.0.post1 OpenEXR==3.5.3
WHEEL_PLATFORMS := manylinux_2_28_x86_64 win_amd64 macosx_13_0_arm64
VERSION         := $(shell sed -n 's/^version = "\(.*\)"/\1/p' blender_manifest.toml)
ZIP             := dist/detp_bake-$(VERSION).zip
BLENDER_EXT      = $$($(PY) -c "import glob, importlib.util, os; d = os.path.dirname(importlib.util.find_spec('bpy').origin); print(glob.glob(os.path.join(d, '*', 'scripts', 'addons_core', 'bl_pkg', 'cli', 'blender_ext.py'))[0])")

# The venv is built first unless another Python is named (PY=...).
NEED_VENV       := $(if $(filter $(VENV)/bin/python,$(PY)),$(STAMP))
MANIFEST_WHEELS := $(shell sed -n 's|^ *"\./\(wheels/[^"]*\.whl\)",*|\1|p' blender_manifest.toml)

# Downloads only when a wheel listed in the manifest is missing (so an offline rebuild works).
wheels: $(NEED_VENV)
	@missing=0; for w in $(MANIFEST_WHEELS); do [ -f "$$w" ] || missing=1; done; \
	if [ $$missing = 0 ]; then echo "wheels: all $(words $(MANIFEST_WHEELS)) present"; exit 0; fi; \
	mkdir -p wheels; \
	for plat in $(WHEEL_PLATFORMS); do for pkg in $(WHEEL_PKGS); do \
	  $(PY) -m pip download -q --only-binary=:all: --no-deps --python-version 3.11 --platform $$plat -d wheels $$pkg \
	    || { echo "error: no $$pkg wheel for $$plat"; exit 1; }; \
	done; done; \
	for w in $(MANIFEST_WHEELS); do \
	  [ -f "$$w" ] || { echo "error: $$w (listed in blender_manifest.toml) was not downloaded"; missing=2; }; \
	done; [ $$missing != 2 ]

extension: $(NEED_VENV) wheels
	@mkdir -p dist
	$(PY) $(BLENDER_EXT) build --source-dir . --output-filepath $(ZIP)
	$(PY) $(BLENDER_EXT) validate $(ZIP)
	@ls -l $(ZIP)

validate: $(NEED_VENV)
	$(PY) $(BLENDER_EXT) validate .

clean:
	rm -rf $(VENV) out dist build wheels *.egg-info

# Mutation testing (issue 16), not part of `make test`: cosmic-ray (in its own venv; the tests run in the project's)
# on quantities, write, bake_job, direct, clipping and estimate's predicate, each against only the tests that cover
# it, in a scratch copy of the checkout. Survivors' report: bench/results/mutation.md. `make mutate MUTATE=write`
# runs one module. About 40 minutes on 2 shared cores.
MUTATE ?=
.venv-mutate/bin/cosmic-ray:
	$(PYTHON) -m venv .venv-mutate
	.venv-mutate/bin/pip install -q cosmic-ray==8.7.0

mutate: $(STAMP) .venv-mutate/bin/cosmic-ray
	nice -n 10 .venv-mutate/bin/python bench/mutate.py $(MUTATE)
.PHONY: mutate
