"""The training companion: kinematic environment, SAC, export and evaluation.

Above ``policy_runtime`` in the import graph; the service imports it only lazily in
CLI subcommands.
"""
