# The two commands a fresh clone needs: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-313 test-313-run test-matrix bench wheels extension validate egl clean

# The current Blender's Python: bpy 5.3.1 runs on Python 3.13 with numpy 2 (Blender 5.1 and later, and
# Debian's 4.3). Found as `python3.13` on PATH if that one runs, else the newest pyenv 3.13.x
# ($$PYENV_ROOT or ~/.pyenv). Name another with PYTHON313=/path/to/python3.13.
ifeq ($(origin PYTHON313), undefined)
PYTHON313 := $(shell for p in "$$(command -v python3.13)" \
  $$(ls -d "$${PYENV_ROOT:-$$HOME/.pyenv}"/versions/3.13*/bin/python3.13 2>/dev/null | sort -rV); do \
  [ -n "$$p" ] && "$$p" -c 'import sys, ensurepip; assert sys.version_info[:2] == (3, 13)' >/dev/null 2>&1 \
  && { echo "$$p"; break; }; done)
endif
VENV313  := .venv313
PY313    := $(VENV313)/bin/python
STAMP313 := $(VENV313)/.installed
# On Python 3.13 `make test` runs these (the whole suite runs on 3.11): the engine against closed forms and the
# brute-force estimator, direct light, the GPU backend, the Blender-facing tests (operator, modal runner, every
# ending of a bake, lightmaps, OIDN on lightmaps: bpy 5.3's compositor is not 5.0's), the extension install and bake, the bake's core and its errors, the end-point gather against brute force,
# the Dask bake (bit for bit against the in-process one), the bad-input checks (ranges, outputs, exit codes, the
# child process, Ctrl-C, fuzzed files), the segments' end faces, the set-up kept between bakes, the GPU gather's
# row tables, lightmap texels at other radii and the coincident-face search (numpy 2's takes, records and
# bincounts), and one bake of
# the demo scene (test_bake_blender.py::test_demo_writes_blend_and_timings). Left to 3.11 only, among others: test_failure_cases.py (40 s
# of the same engine code on harder scenes) and test_sampling.py (the QMC sequences' statistics).
TESTS_313 := tests/test_engine.py tests/test_estimate.py tests/test_direct.py tests/test_gpu_estimate.py \
  tests/test_bake_blender.py tests/test_ui.py tests/test_lightmap.py tests/test_endings.py tests/test_extension.py \
  tests/test_batches.py tests/test_errors.py tests/test_crossings.py tests/test_distributed.py \
  tests/test_planes.py tests/test_lattice.py tests/test_gl_opener.py tests/test_records.py tests/test_memo.py tests/test_clock.py \
  tests/test_input_validation.py tests/test_portals.py tests/test_through_surfaces.py tests/test_spot_radius.py \
  tests/test_end_face.py tests/test_setup_cache.py tests/test_oidn_blender.py \
  tests/test_gpu_rows.py tests/test_texel_radius.py tests/test_coincident.py tests/test_coincident_pairs.py \
  tests/test_direct_parts.py

$(STAMP): requirements.txt pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (bpy 5.0.1 needs Python 3.11)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

# Mesa's EGL (llvmpipe) lets the GPU backend run on machines without a GPU; Xvfb and Mesa's GLX let the
# tests open the GLX route too (tests/test_gl_opener.py: the route Windows- and macOS-like loaders leave).
egl:
	@if ! ldconfig -p | grep -q libEGL_mesa || ! ldconfig -p | grep -q libGLX_mesa || ! command -v Xvfb >/dev/null; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing Mesa EGL and GLX, and Xvfb (libegl-mesa0, libglx-mesa0, libgl1-mesa-dri, xvfb)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libglx-mesa0 libgl1-mesa-dri xvfb >/dev/null; \
	  else echo "warning: Mesa EGL/GLX or Xvfb is missing; the GPU backend will fall back to the CPU"; fi; \
	fi

demo: $(STAMP) egl
	$(PY) -m detp_bake demo --out out

$(STAMP313): requirements-313.txt pyproject.toml
	@[ -n "$(PYTHON313)" ] || { echo "error: no Python 3.13 found (set PYTHON313=/path/to/python3.13)"; exit 2; }
	$(PYTHON313) -m venv $(VENV313)
	$(PY313) -m pip install -q --upgrade pip
	$(PY313) -m pip install -q -r requirements-313.txt
	$(PY313) -m pip install -q --no-deps -e .
	touch $(STAMP313)

# The suite's files spread over one pytest-xdist worker per core (a whole file to a worker: its module
# fixtures are built once, as in one process). PYTEST_JOBS= (empty) runs in one process.
PYTEST_JOBS ?= -n auto --dist loadfile

# The whole suite on Python 3.11 (bpy 5.0.1, numpy 1.26), then TESTS_313 on Python 3.13 (bpy 5.3.1, numpy 2).
test: $(STAMP) egl
	$(PY) -m pytest -q $(PYTEST_JOBS) tests
	@$(MAKE) --no-print-directory test-313

test-313:
	@if [ -z "$(PYTHON313)" ]; then \
	  echo "skipped: the Python 3.13 / bpy 5.3.1 / numpy 2 tests: no Python 3.13 on PATH or under pyenv (set PYTHON313=...)"; \
	else $(MAKE) --no-print-directory test-313-run; fi

test-313-run: $(STAMP313) egl
	$(PY313) -m pytest -q -p no:cacheprovider $(PYTEST_JOBS) $(TESTS_313)

# The extension built, installed into an empty profile and baked through (test_extension.py), and every ending
# of a bake (test_endings.py), on each Blender line the manifest admits: the LTS lines 4.2 and 4.5 (Python 3.11)
# and the newest 5.x (Python 3.13). Not part of `make test` (a bpy wheel of ~300 MB per line). Each line gets
# its own venv, matrix/bpy-LINE (gitignored), with the newest bpy of that line and the numpy that Blender line
# ships (bpy 4.2 on PyPI would take numpy 2; Blender 4.2 has 1.26), and the newest 5.x again with the oldest
# numpy 2 it admits, 2.2, which Debian 13's Blender 4.3 runs on. LINE:PYTHON:REQUIREMENTS (comma-separated).
MATRIX       := 4.2:$(PYTHON):bpy~=4.2.0,numpy==1.26.4 4.5:$(PYTHON):bpy~=4.5.0,numpy==1.26.4 \
                5:$(PYTHON313):bpy~=5.0 5-numpy2.2:$(PYTHON313):bpy~=5.0,numpy==2.2.6
MATRIX_PKGS  := moderngl==5.13.0 glcontext==3.1.0 embreex==4.4.0.post1 OpenEXR==3.5.3 pytest==9.2.0
MATRIX_TESTS := tests/test_extension.py tests/test_endings.py
# The tests import the engine as ``detp_bake`` from this checkout (tests/conftest.py): each line's venv gets the
# editable install of it, as .venv does (again where the venv's ``detp_bake`` is another checkout's or none).
MATRIX_HERE  := import importlib.util as u, os, sys; s = u.find_spec('detp_bake'); \
  sys.exit(not s or os.path.realpath(list(s.submodule_search_locations)[0]) != os.path.realpath('.'))

test-matrix: wheels egl
	@fail=; for spec in $(MATRIX); do \
	  line=$${spec%%:*}; rest=$${spec#*:}; py=$${rest%%:*}; req=$$(echo "$${rest#*:}" | tr , ' '); v=matrix/bpy-$$line; \
	  if [ -z "$$py" ] || ! "$$py" -c '' 2>/dev/null; then echo "test-matrix: skipped Blender $$line: no Python for it"; continue; fi; \
	  if [ ! -f $$v/.installed ]; then \
	    "$$py" -m venv $$v && $$v/bin/python -m pip install -q --upgrade pip \
	    && $$v/bin/python -m pip install -q $$req $(MATRIX_PKGS) && touch $$v/.installed \
	    || { fail="$$fail $$line(install)"; continue; }; \
	  fi; \
	  $$v/bin/python -c "$(MATRIX_HERE)" 2>/dev/null || $$v/bin/python -m pip install -q --no-deps -e . \
	    || { fail="$$fail $$line(install)"; continue; }; \
	  echo "== Blender $$line: $$($$v/bin/python -c 'import bpy, numpy, sys; print("bpy", bpy.app.version_string, "on Python", sys.version.split()[0], "with numpy", numpy.__version__)')"; \
	  $$v/bin/python -m pytest -q -p no:cacheprovider $(MATRIX_TESTS) || fail="$$fail $$line"; \
	done; \
	if [ -n "$$fail" ]; then echo "test-matrix: failed on Blender$$fail"; exit 1; fi

bench: $(STAMP) egl
	$(PY) bench/seed_table.py
	$(PY) bench/speed_accuracy.py

# The extension zip: dist/detp_bake-<version>.zip, built and validated with Blender's own extension CLI
# (bl_pkg/cli/blender_ext.py, shipped in the bpy wheel). Wheels of the dependencies for each platform in
# blender_manifest.toml go in wheels/ (not in git; numpy is not bundled: Blender ships it).
# Without a venv here: make extension PY=/path/to/python (a Python 3.11 with bpy 5.0.1).
WHEEL_PKGS      := moderngl==5.13.0 glcontext==3.1.0 embreex==4.4.0.post1 OpenEXR==3.5.3
WHEEL_PLATFORMS := manylinux_2_28_x86_64 win_amd64 macosx_13_0_arm64
# Python 3.11: Blender 4.2-5.0; Python 3.13: Blender 5.1 and later (and Debian's 4.3 build).
WHEEL_PYTHONS   := 3.11 3.13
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
	for py in $(WHEEL_PYTHONS); do for plat in $(WHEEL_PLATFORMS); do for pkg in $(WHEEL_PKGS); do \
	  $(PY) -m pip download -q --only-binary=:all: --no-deps --python-version $$py --platform $$plat -d wheels $$pkg \
	    || { echo "error: no $$pkg wheel for Python $$py on $$plat"; exit 1; }; \
	done; done; done; \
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
	rm -rf $(VENV) $(VENV313) .venv-mutate matrix out dist build wheels *.egg-info

# Mutation testing (issue 16), not part of `make test`: cosmic-ray (in its own venv; the tests run in the project's)
# on quantities, write, bake_job, direct, clipping and estimate's predicate, and (issue 28) the modules of issues
# 23, 24 and 27 (bench/mutate.py's MODULES), each against only the tests that cover it, in a scratch copy of the
# checkout. Survivors' report: bench/results/mutation.md. `make mutate MUTATE=write` runs one module. About 40
# minutes for the first six and 55 for the nine others (four of them sampled) on 2 shared cores.
MUTATE ?=
.venv-mutate/bin/cosmic-ray:
	$(PYTHON) -m venv .venv-mutate
	.venv-mutate/bin/pip install -q cosmic-ray==8.7.0

mutate: $(STAMP) .venv-mutate/bin/cosmic-ray
	nice -n 10 .venv-mutate/bin/python bench/mutate.py $(MUTATE)
.PHONY: mutate

# A real-window test of the Bake button (opt-in, not part of `make test`; needs root, downloads about 1 GB):
# Debian 13's blender 4.3.2 in a debootstrap chroot cached in build/gui-chroot, Xvfb, xdotool, tesseract.
# GUI_ZIP=path tests that zip instead of building one; screenshots land in build/gui-out/. See docs/gui-test.md.
.PHONY: gui-test
gui-test:
	nice -n 10 sh gui/gui_test.sh
