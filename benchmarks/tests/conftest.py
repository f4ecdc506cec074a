"""The benchmark scripts' own tests: the scripts are modules of the folder above."""

import os
import pathlib
import sys

import jax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
jax.config.update("jax_enable_x64", True)
os.environ.setdefault("ASMC_TEST_FULL_OPT", "0")
