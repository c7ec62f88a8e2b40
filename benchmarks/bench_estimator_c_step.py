"""Benchmark: the estimator's C step alone, through a small C driver that dlopens the FMU binary
(the one `fastrot fmu build` makes) and times set inputs + doStep + get outputs, and doStep alone.
Target: <= 1 us per doStep.

    python benchmarks/bench_estimator_c_step.py [STEPS]
"""

import subprocess
import sys
import tempfile
from pathlib import Path

from bench_estimator_build import compile_driver, unpack


def main() -> None:
    steps = sys.argv[1] if len(sys.argv) > 1 else "2000000"
    with tempfile.TemporaryDirectory() as name:
        directory = Path(name)
        for fmi_version in (2, 3):
            sources, library = unpack(fmi_version, directory)
            driver = compile_driver(fmi_version, sources, directory / f"driver{fmi_version}", ["-O2"])
            print(subprocess.run([str(driver), str(library), "step", steps], check=True, capture_output=True,
                                 text=True).stdout, end="")


if __name__ == "__main__":
    main()
