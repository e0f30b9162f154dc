"""Hardware abstraction: the driver interface, the simulated rig and the real adapters."""
