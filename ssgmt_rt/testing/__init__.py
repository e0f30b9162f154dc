"""Test support that scripts and benchmarks import too: the daemon harness (``daemon``), the
stand-in rig and controllers (``standins``, ``standin_models``), the dashboard process
(``dashboard``) and the protocol's hypothesis strategies (``protocol_strategies``: the only
module here that imports hypothesis). Nothing in the layers imports this package."""
