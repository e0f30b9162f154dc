# NF BP4610 remote-control command table.
#
# !!! BELIEVED CORRECT, MUST BE CHECKED AGAINST THE MAKER'S MANUAL BEFORE USE ON THE AMPLIFIER !!!
#
# No public source found lists the BP4610's command strings (see shared/spec/hardware.md): the
# entries below are SCPI-style guesses built from the functions the instrument is known to have
# (CV/CC mode, output on/off, external-input gain, +/- voltage and current limits, status and error
# queue). Before connecting a real BP4610, compare every line with the "Remote control" chapter of
# the BP4610 instruction manual and correct it here; the adapter (drivers/lab/bp4610.py) reads only
# this file, so no code change is needed. Point rig.amplifier.commands at an edited copy if you
# prefer to keep this one as shipped.
#
# Placeholders use Python str.format syntax: "{}" (a word from a *_values map) or "{:g}" (a number).
# The pyvisa-sim file beside this one (bp4610-sim.yaml) answers exactly these strings; edit both.

identify: "*IDN?"                      # answer must contain identity_contains
identity_contains: "BP4610"
clear_status: "*CLS"

mode_set: ":SOURce:FUNCtion:MODE {}"
mode_query: ":SOURce:FUNCtion:MODE?"
mode_values: {current: "CC", voltage: "CV"}

# external-input transconductance in current mode (A per V at the EXT input)
gain_set: ":SOURce:CURRent:EXTernal:GAIN {:g}"
gain_query: ":SOURce:CURRent:EXTernal:GAIN?"

# symmetric limits: the same magnitude is applied to + and -
current_limit_set: ":SOURce:CURRent:LIMit {:g}"
current_limit_query: ":SOURce:CURRent:LIMit?"
voltage_limit_set: ":SOURce:VOLTage:LIMit {:g}"
voltage_limit_query: ":SOURce:VOLTage:LIMit?"

output_set: ":OUTPut:STATe {}"
output_query: ":OUTPut:STATe?"
output_values: {"on": "1", "off": "0"}

# error queue: read until the answer starts with no_error_prefix (at most 16 reads)
error_query: ":SYSTem:ERRor?"
no_error_prefix: "0,"

# status: an integer whose set bits are named below (bit number: fault name)
status_query: ":STATus:QUEStionable:CONDition?"
status_bits:
  0: "over-current (output current limit reached)"
  1: "over-voltage (output voltage limit reached)"
  2: "over-temperature"
  3: "output protection tripped (output switched off)"
  4: "power-supply fault"
