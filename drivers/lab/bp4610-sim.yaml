# pyvisa-sim description of an NF BP4610 answering the commands of bp4610-commands.yaml.
# Open it with pyvisa.ResourceManager("<this file>@sim") and resource "ASRL1::INSTR" (serial) or
# "USB0::0x0D4A::0x0042::SIM0001::INSTR" (USB). It stores values only (pyvisa-sim cannot make
# state interact: see tests/fakes/bp4610_fake.py for that). The command strings are as unverified
# as the table's: edit both together.
spec: "1.1"
devices:
  BP4610:
    eom:
      ASRL INSTR:
        q: "\n"
        r: "\n"
      USB INSTR:
        q: "\n"
        r: "\n"
    error:
      error_queue:
        - q: ":SYSTem:ERRor?"
          default: '0,"No error"'
          command_error: '-100,"Command error"'
          query_error: '-400,"Query error"'
    dialogues:
      - q: "*IDN?"
        r: "NF Corporation,BP4610,SIM0001,1.00"
      - q: "*CLS"
      - q: ":STATus:QUEStionable:CONDition?"
        r: "0"
    properties:
      mode:
        default: "CV"
        getter:
          q: ":SOURce:FUNCtion:MODE?"
          r: "{:s}"
        setter:
          q: ":SOURce:FUNCtion:MODE {:s}"
        specs:
          valid: ["CC", "CV"]
          type: str
      gain:
        default: 1.0
        getter:
          q: ":SOURce:CURRent:EXTernal:GAIN?"
          r: "{:g}"
        setter:
          q: ":SOURce:CURRent:EXTernal:GAIN {}"
        specs:
          min: 0.01
          max: 10.0
          type: float
      current_limit:
        default: 10.5
        getter:
          q: ":SOURce:CURRent:LIMit?"
          r: "{:g}"
        setter:
          q: ":SOURce:CURRent:LIMit {}"
        specs:
          min: 0.1
          max: 10.5
          type: float
      voltage_limit:
        default: 63.0
        getter:
          q: ":SOURce:VOLTage:LIMit?"
          r: "{:g}"
        setter:
          q: ":SOURce:VOLTage:LIMit {}"
        specs:
          min: 1.0
          max: 63.0
          type: float
      output:
        default: 0
        getter:
          q: ":OUTPut:STATe?"
          r: "{:d}"
        setter:
          q: ":OUTPut:STATe {:d}"
        specs:
          valid: [0, 1]
          type: int
resources:
  ASRL1::INSTR:
    device: BP4610
  USB0::0x0D4A::0x0042::SIM0001::INSTR:
    device: BP4610
