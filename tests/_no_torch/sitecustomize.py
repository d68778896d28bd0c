"""Put on PYTHONPATH by tests that need a Python without torch and SB3 (the robot-PC install):
importing either raises ModuleNotFoundError, as where they are not installed."""

import importlib.abc
import sys

BLOCKED = ("torch", "stable_baselines3", "tensorboard")


class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked: a test of the install without torch)", name=name)
        return None


sys.meta_path.insert(0, _Block())
