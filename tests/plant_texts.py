"""Plants files of one's own, as text, shared by the tests of `cosim design --plants` and of
``[plant] plants_file``: a nominal N0 and three plants near it, and the same with its time
scaled."""

import re

#: The nominal N0 of the engineer's examples, a [nominal] table.
NOMINAL_N0 = """[nominal]
name = "N0"
num = [193.6, 4.16e5]
den = [1.0, 521.3, 4.5e4]
"""

#: N0 and three plants near it (A2's poles farther apart), in the format of models/plants.toml.
OWN_PLANTS = "\n" + NOMINAL_N0 + """
[[identified]]
name = "A1"
num = [190.0, 4.1e5]
den = [1.0, 510.0, 4.4e4]

[[identified]]
name = "A2"
num = [195.0, 4.2e5]
den = [1.0, 300.0, 4.5e4]

[[identified]]
name = "A3"
num = [197.0, 4.2e5]
den = [1.0, 560.0, 4.6e4]
"""


def time_scaled_plants(text: str, factor: float) -> str:
    """``text`` with time scaled by ``factor`` (s -> s / factor): coefficients a rad/s-for-Hz
    slip multiplies by 2 pi (b1, a1) and 4 pi^2 (b0, a0)."""
    def scaled(match):
        b1, b0, a1, a0 = (float(x) for x in match.groups())
        return (f"num = [{b1 * factor!r}, {b0 * factor ** 2!r}]\n"
                f"den = [1.0, {a1 * factor!r}, {a0 * factor ** 2!r}]")
    return re.sub(r"num = \[(\S+), (\S+)\]\nden = \[1\.0, (\S+), (\S+)\]", scaled, text)
