"""The simulated rig: physics plant, sensing coil, lock-in, amplifier and sensor emulators."""
