# Two entry points, each sets itself up on first use:
#   make demo   run the main job on the built-in scene
#   make test   run the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test typecheck bench clean web

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test,dev,bench,pathtrace]'
	touch $(STAMP)

demo: $(STAMP) web
	$(BIN)/flatcloud demo --out out/demo

test: typecheck web
	cd $(WEB) && node --test test/*.test.js
	$(BIN)/python -m pytest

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
		proto/flatcloud.proto kernels/flat3d.glsl kernels/view_pass.glsl kernels/light_draw_slice.glsl
	cd $(WEB) && node build.mjs
web: $(WEB)/dist/index.html

bench: $(STAMP)
	$(BIN)/flatcloud bench sim --out out/bench/sim.json

clean:
	rm -rf $(VENV) out build *.egg-info $(WEB)/node_modules $(WEB)/dist
