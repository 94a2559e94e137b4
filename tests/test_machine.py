"""The machine line every reported figure carries: cpuinfo read by hand-written examples."""

from __future__ import annotations

import platform

from uatorchrl.machine import cpu_generation, cpu_model

# two processors of a 2-core AMD EPYC VM, as its /proc/cpuinfo lists them (trimmed)
EPYC = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 23
model\t\t: 1
model name\t: AMD EPYC
cpu MHz\t\t: 1996.249
flags\t\t: fpu avx2 fma

processor\t: 1
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 17
model name\t: another CPU
cpu MHz\t\t: 3000.000
"""

# an ARM machine's cpuinfo has no model name, family or clock
ARM = """processor\t: 0
BogoMIPS\t: 50.00
CPU implementer\t: 0x41
CPU part\t: 0xd0c
"""


def test_the_first_processor_names_the_machine(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text(EPYC)
    assert cpu_model(str(f)) == "AMD EPYC"
    assert cpu_generation(str(f)) == "family 23 model 1, 2.0 GHz"


def test_a_cpuinfo_without_those_fields_falls_back(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text(ARM)
    assert cpu_generation(str(f)) == ""
    assert cpu_model(str(f)) == (platform.processor() or platform.machine())
    missing = str(tmp_path / "absent")
    assert cpu_generation(missing) == ""
    assert cpu_model(missing) == (platform.processor() or platform.machine())


def test_a_clock_that_is_not_a_number_is_left_out(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text("cpu family\t: 6\nmodel\t\t: 143\ncpu MHz\t\t: unknown\n")
    assert cpu_generation(str(f)) == "family 6 model 143"
