"""The OpenMP spin default reaches libgomp: it is in the environment when torch is first
imported, through every hsm_ros module that imports it, and a user's own choice stands."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from hsm_ros.openmp import SPIN_COUNT

# Records GOMP_SPINCOUNT at the moment torch is first imported, then imports the module named.
PROBE = """
import importlib, json, os, sys
seen = {}
class Watch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" and "torch" not in seen:
            seen["torch"] = os.environ.get("GOMP_SPINCOUNT")
        return None
sys.meta_path.insert(0, Watch())
importlib.import_module(sys.argv[1])
print(json.dumps(seen))
"""


def spin_count_when_torch_loads(module: str, **environment: str) -> str | None:
    clean = {name: value for name, value in os.environ.items() if name not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    output = subprocess.run([sys.executable, "-c", PROBE, module], env={**clean, **environment}, check=True,
                            capture_output=True, text=True).stdout
    seen = json.loads(output)
    assert "torch" in seen, f"importing {module} did not import torch"
    return seen["torch"]


@pytest.mark.parametrize("module", ["hsm_ros.model.network", "hsm_ros.model.inference", "hsm_ros.export.exporter",
                                    "hsm_ros.bench.model", "hsm_ros.training.train"])
def test_every_module_that_loads_torch_sets_the_spin_count_first(module):
    # The default is set before the package's imports load torch (libgomp reads its environment
    # once, when it loads). The tools import these inside main(); the matcher and the node import
    # the network's modules when they build a torch network.
    assert spin_count_when_torch_loads(module) == str(SPIN_COUNT)


def test_a_users_choice_stands():
    # A user's GOMP_SPINCOUNT is kept, and none is set under a user's OMP_WAIT_POLICY (GOMP_SPINCOUNT
    # would override the policy's spinning).
    assert spin_count_when_torch_loads("hsm_ros.model.network", GOMP_SPINCOUNT="50") == "50"
    assert spin_count_when_torch_loads("hsm_ros.model.network", OMP_WAIT_POLICY="passive") is None
