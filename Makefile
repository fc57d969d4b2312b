# The two commands: `make demo` (the paper's experiments through the node graph) and `make test`.
# Both build what they need: a venv in .venv from requirements.txt + constraints.txt.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
JOBS   ?= 2

.PHONY: setup demo demo-core test bench faults attack scale clean

setup: $(STAMP)

$(STAMP): requirements.txt constraints.txt setup.py setup.cfg package.xml
	$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if (3, 10) <= v <= (3, 14) else "Python 3.10-3.14 is needed for the ROS 2 Jazzy wheels")'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt -c constraints.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $@

demo: setup
	$(VENV)/bin/mems-ilc paper --backend graph --out runs/paper --jobs $(JOBS)
	$(VENV)/bin/mems-ilc arrays config/experiments/array_d_4stages_beta.yaml --out runs/arrays

demo-core: setup
	$(VENV)/bin/mems-ilc paper --backend core --out runs/paper-core --jobs $(JOBS)

test: setup
	$(PY) -m pytest -n $(JOBS) -q test

bench: setup
	$(PY) -m mems_ilc_ros.bench

faults: setup
	$(VENV)/bin/mems-ilc faults --out runs/faults --kill-each

attack: setup
	$(PY) -m mems_ilc_ros.attack --out runs/attack

# the graph over processes, test hosts (network namespaces: needs root) and 4 cameras, and on a bad network
scale: setup
	$(PY) -m mems_ilc_ros.scale --out runs/scale

clean:
	rm -rf $(VENV) build install log runs .pytest_cache
