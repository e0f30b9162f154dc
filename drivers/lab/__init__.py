"""Real adapters: NI cRIO, Zurich Instruments MFLI, NF BP4610, composed into the lab rig."""
