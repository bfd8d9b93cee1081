# The two commands of the README: `make test` and `make demo`. Both build .venv on first use.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
DEVICE  ?= cpu

.PHONY: test demo profile venv clean system-deps

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	# torch first, pinned, so nothing below pulls a multi-GB CUDA build
	$(VPY) -m pip install -q -c constraints.txt torch==2.13.0
	# every other package at the version constraints.txt records (the benchmark's environment)
	$(VPY) -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

# Debian packages the data tests need (sweethome3d-furniture); idempotent, skips without root
system-deps:
	sh scripts/install-system-deps.sh

test: $(STAMP) system-deps
	$(VPY) -m pytest -q

# The main job: a ToW3D drag edit of the shipped default chair, as a USD timeline with before/after renders
demo: $(STAMP)
	mkdir -p usd_out
	$(VPY) -m tow3d_warp.cli edit --task examples/tasks/demo_chair.json --device $(DEVICE) --out usd_out/demo.usdc
	$(VPY) -m tow3d_warp.cli usd-info usd_out/demo.usdc --filmstrip usd_out/demo_filmstrip.png

profile: $(STAMP)
	$(VPY) -m tow3d_warp.cli profile --device $(DEVICE) --json usd_out/profile_$(DEVICE).json

clean:
	rm -rf $(VENV) .warp_cache
