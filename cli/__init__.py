"""The ``g1reach`` command line (:mod:`cli.main`); layer 5, above the service and training."""
