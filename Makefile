# Two entry points, each sets itself up on first use:
#   make demo   run the main job on the built-in scene
#   make test   run the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-bundled-pocl typecheck bench clean web

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test,dev,bench,pathtrace]'
	touch $(STAMP)

# A system OpenCL (Debian's pocl-opencl-icd) beside pip's PoCL, where this host can install one:
# docker/system-opencl.sh says why and what it does; `flatcloud doctor` shows what is used.
OPENCL := $(VENV)/.system-opencl
$(OPENCL): docker/system-opencl.sh
	sh docker/system-opencl.sh
	mkdir -p $(VENV) && touch $(OPENCL)

demo: $(STAMP) $(OPENCL) web
	$(BIN)/flatcloud demo --out out/demo

# The device matrix: the whole suite on the OpenCL flatcloud picks (the newest LLVM: the system PoCL
# where there is one), then the kernel, pipeline and stream tests again on pip's PoCL alone, system
# ICDs hidden (what a user gets from pip alone); where that PoCL cannot compile on this CPU, its leg
# checks that flatcloud says so in one line, and skips the rest with the reason.
NO_ICDS := build/no-icd-vendors
BUNDLED_TESTS := tests/server/sim/test_kernels.py tests/server/sim/test_pipeline.py tests/server/sim/test_smoothing_variants.py tests/server/sim/test_build_guard.py \
	tests/server/serve/test_stream.py tests/server/serve/test_stream_cells.py
test: typecheck web $(OPENCL)
	cd $(WEB) && node --test test/*.test.js
	$(BIN)/python -m pytest
	$(MAKE) --no-print-directory test-bundled-pocl

test-bundled-pocl: $(STAMP)
	mkdir -p $(NO_ICDS)
	OCL_ICD_VENDORS=$(CURDIR)/$(NO_ICDS) FLATCLOUD_TEST_LEG=bundled-pocl $(BIN)/python -m pytest $(BUNDLED_TESTS)

# mypy cannot follow setuptools' editable finder (flatcloud.server lives in server/, ...),
# so the package-dir mapping of pyproject.toml is linked into build/typecheck/flatcloud,
# afresh on every run (new and removed modules need no reinstall), and checked there.
TYPES := build/typecheck
typecheck: $(STAMP)
	rm -rf $(TYPES) && mkdir -p $(TYPES)/flatcloud
	$(BIN)/python -c 'import os, tomllib; dirs = tomllib.load(open("pyproject.toml", "rb"))["tool"]["setuptools"]["package-dir"]; \
	  links = {f"flatcloud/{n}": f"flatcloud/{n}" for n in os.listdir("flatcloud") if n != "__pycache__"}; \
	  links.update({k.replace(".", "/"): v for k, v in dirs.items() if "." in k}); \
	  [os.symlink(os.path.abspath(src), os.path.join("$(TYPES)", dst)) for dst, src in links.items()]'
	cd $(TYPES) && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml --cache-dir $(CURDIR)/build/mypy_cache -p flatcloud

# The browser viewer (client/web): npm ci from the committed lockfile, then esbuild bundles
# the page into client/web/dist, package data of flatcloud.client that `serve` sends on GET /.
WEB := client/web
$(WEB)/node_modules/.package-lock.json: $(WEB)/package-lock.json
	cd $(WEB) && npm ci --no-audit --no-fund --ignore-scripts
$(WEB)/dist/index.html: $(WEB)/node_modules/.package-lock.json $(WEB)/build.mjs $(wildcard $(WEB)/src/* $(WEB)/src/glsl/*) \
		proto/flatcloud.proto kernels/glsl/flat3d.glsl kernels/glsl/view_pass.glsl kernels/glsl/light_draw_slice.glsl
	cd $(WEB) && node build.mjs
web: $(WEB)/dist/index.html

bench: $(STAMP)
	$(BIN)/flatcloud bench sim --out out/bench/sim.json

clean:
	rm -rf $(VENV) out build *.egg-info $(WEB)/node_modules $(WEB)/dist
