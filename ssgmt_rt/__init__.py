"""ssgmt-rt: control software for a self-sensing giant magnetostrictive actuator turning tool.

Unit convention (one, documented here and in README): SI inside, with the unit in the name where a
value crosses a module boundary (``_m``, ``_um``, ``_a``, ``_v``, ``_hz``, ``_s``, ``_am`` for A/m,
``_c`` for degrees Celsius, ``_rad``, ``_n`` for newtons).
"""

__version__ = "0.1.0"
