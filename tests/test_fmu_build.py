"""Building the DcmEstimator FMU: valid descriptions, the cache, the `fastrot fmu build` command,
a missing compiler, `fmpy compile` from the shipped sources, and `pip install .` (slow)."""

import hashlib
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from fastrot import fmu
from fastrot.estimator import Estimator
from test_fmu_behaviour import FMPY
from test_fmu_streams import tumbling_stream

REPOSITORY = Path(__file__).resolve().parents[1]
STREAM = tumbling_stream(count=600)


def run_cli(*arguments, env=None, cwd=REPOSITORY, python=sys.executable):
    return subprocess.run([python, "-m", "fastrot.cli", *arguments], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, **(env or {})}, timeout=300)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_fmpy_validation_finds_no_problem(fmi_version):
    assert validate_fmu(str(fmu.build(fmi_version))) == []
    # The stricter checks fmpy does not run by default: structured-name grammar, model structure.
    read_model_description(str(fmu.build(fmi_version)), validate_variable_names=True, validate_model_structure=True)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_fmu_ships_its_sources_and_declares_the_capabilities(fmi_version):
    with zipfile.ZipFile(fmu.build(fmi_version)) as archive:
        names = set(archive.namelist())
        description = archive.read("modelDescription.xml").decode()
    assert {"sources/dcm_estimator.c", "sources/model.c", f"sources/fmi{fmi_version}_glue.c",
            "sources/fmu_variables.h"} <= names
    assert ("sources/buildDescription.xml" in names) == (fmi_version == 3)
    state = "FMUstate" if fmi_version == 2 else "FMUState"
    for capability in ("canHandleVariableCommunicationStepSize", f"canGetAndSet{state}", f"canSerialize{state}"):
        assert f'{capability}="true"' in description


@pytest.fixture
def private_sources(tmp_path, monkeypatch) -> tuple[Path, Path]:
    """fastrot.fmu building from a copy of the sources (estimator/, fmu_src/) into its own cache."""
    monkeypatch.setenv("FASTROT_CACHE_DIR", str(tmp_path / "cache"))
    core, glue = tmp_path / "src" / "estimator", tmp_path / "src" / "fmu_src"
    shutil.copytree(REPOSITORY / "estimator", core)
    shutil.copytree(REPOSITORY / "fmu_src", glue, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(fmu, "_source_directories", lambda: (core, glue))
    return core, glue


def test_build_is_cached_and_rebuilt_when_a_source_or_the_table_changes(private_sources):
    _, glue = private_sources
    first = fmu.build(2)
    stamp = first.stat().st_mtime_ns
    assert fmu.build(2) == first and first.stat().st_mtime_ns == stamp  # cache hit: not rebuilt
    with open(glue / "model.c", "a") as source:
        source.write("\n/* a change */\n")
    second = fmu.build(2)
    assert second != first and second.is_file()
    table = (glue / "variables.py").read_text()
    (glue / "variables.py").write_text(table.replace("Rejected samples", "Rejected IMU samples")
                                       .replace('"s", 0.085, 0.0, 1.0', '"s", 0.085, 0.0, 0.5'))
    third = fmu.build(2)
    assert third not in (first, second)
    with zipfile.ZipFile(third) as archive:
        assert 'name="magLatency"' in archive.read("modelDescription.xml").decode()
        assert "0.5" in archive.read("sources/fmu_variables.h").decode().split('"magLatency"')[1].split("}")[0]


def test_a_parallel_build_never_replaces_the_cached_fmu(private_sources, monkeypatch):
    first = fmu.build(2)
    inode = first.stat().st_ino
    # a second builder that started before the first one finished, and finishes now
    monkeypatch.setattr(Path, "is_file", lambda self: False if self == first else os.path.isfile(self))
    assert fmu.build(2) == first
    # the same file, and nothing left of the second build: beside the FMU only its digest and the publish lock
    assert first.stat().st_ino == inode
    assert sorted(p.name for p in first.parent.iterdir()) == [".publish.lock", first.name, f"{first.name}.sha256"]


def test_build_output_path_and_directory(tmp_path):
    file_target = fmu.build(3, output=tmp_path / "out" / "estimator3.fmu")
    assert file_target == tmp_path / "out" / "estimator3.fmu" and file_target.is_file()
    directory_target = fmu.build(2, output=tmp_path)
    assert directory_target == tmp_path / "DcmEstimator.fmu" and directory_target.is_file()
    with pytest.raises(fmu.FmuBuildError, match="fmi_version must be 2 or 3"):
        fmu.build(4)


def test_cli_builds_and_prints_the_path(tmp_path):
    completed = run_cli("fmu", "build", "--fmi-version", "3", "--output", str(tmp_path / "cli.fmu"))
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.strip() == str(tmp_path / "cli.fmu")
    assert validate_fmu(str(tmp_path / "cli.fmu")) == []


@pytest.mark.parametrize("environment, expected", [
    ({"CC": "/nonexistent/bin/cc"}, "CC='/nonexistent/bin/cc' is not an executable"),
    ({"CC": "", "PATH": "/nonexistent"}, "no C compiler found"),
])
def test_missing_compiler_is_one_clear_line(tmp_path, environment, expected):
    completed = run_cli("fmu", "build", env={"FASTROT_CACHE_DIR": str(tmp_path), **environment})
    assert completed.returncode != 0
    assert "Traceback" not in completed.stderr
    lines = completed.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fastrot: error:") and expected in lines[0]


def test_missing_compiler_raises_from_the_api(tmp_path, monkeypatch):
    monkeypatch.setenv("FASTROT_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "/nonexistent/bin/cc")
    with pytest.raises(fmu.CompilerNotFoundError, match="not an executable"):
        fmu.build(2)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_fmpy_compile_rebuilds_from_the_shipped_sources(fmi_version, tmp_path):
    """`fmpy compile` (CMake, from sources/ and the description's source list) builds a binary
    that gives the same outputs. Its binary does not link libm (fmpy compile ignores libraries,
    measured); it loads here because the Python process has libm already."""
    # The binary is left out, so the one in the result can only come from fmpy compile. (Replacing
    # an existing one is not reliable: CMake's install skips a file whose time differs from the new
    # one's by less than a second, and fmpy compile extracts the FMU just before it builds.)
    rebuilt = tmp_path / "Rebuilt.fmu"
    with zipfile.ZipFile(fmu.build(fmi_version)) as original, zipfile.ZipFile(rebuilt, "w") as stripped:
        for name in original.namelist():
            if not name.endswith(".so"):
                stripped.writestr(name, original.read(name))
    completed = subprocess.run([*FMPY, "compile", str(rebuilt)], capture_output=True, text=True,
                               timeout=300, cwd=tmp_path)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    with zipfile.ZipFile(rebuilt) as archive:
        assert any(n.endswith(".so") for n in archive.namelist()), "fmpy compile built no binary"
    with Estimator(fmi_version=fmi_version) as built, Estimator(fmi_version=fmi_version, fmu_path=rebuilt) as compiled:
        expected = built.run(STREAM.samples, STREAM.mag_count, STREAM.h)
        result = compiled.run(STREAM.samples, STREAM.mag_count, STREAM.h)
    for key in expected:
        np.testing.assert_array_equal(result[key], expected[key], err_msg=key)


def test_table_defaults_equal_the_cores_defaults(tmp_path):
    """The FMU applies the table's start values; they must be the core's dcm_default_params()."""
    generator = fmu._load_generator(REPOSITORY / "fmu_src")
    parameters = [v for v in generator.table.VARIABLES if v.causality == "parameter"]
    program = tmp_path / "defaults.c"
    program.write_text("#include <stdio.h>\n#include \"dcm_estimator.h\"\nint main(void) {\n"
                       "    DcmParams p;\n    dcm_default_params(&p);\n"
                       + "".join(f'    printf("%s %.17g\\n", "{v.name}", (double)p.{v.c_field});\n' for v in parameters)
                       + "    return 0;\n}\n")
    executable = tmp_path / "defaults"
    subprocess.run(["cc", "-std=c99", f"-I{REPOSITORY / 'estimator'}", str(program),
                    str(REPOSITORY / "estimator" / "dcm_estimator.c"), "-o", str(executable), "-lm"], check=True)
    printed = dict(line.split() for line in subprocess.run([str(executable)], capture_output=True, text=True,
                                                           check=True).stdout.splitlines())
    for variable in parameters:
        assert float(printed[variable.name]) == float(variable.start), variable.name


@pytest.mark.slow
def test_non_editable_install_builds_the_fmu_from_the_installed_package(tmp_path):
    """`pip install .` into a fresh virtual environment (the runtime dependencies come from this
    machine's site packages; pip fetches only the build backend), then `fastrot fmu build` and the
    sensor model and the controller run far from the checkout: the C sources must have travelled inside
    the wheel."""
    environment = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(environment)], check=True)
    python = environment / "bin" / "python"
    # from a copy without the checkout's build/ folder: setuptools packs whatever an earlier install left
    # there, which hid a C source missing from the package list
    source = tmp_path / "source"
    shutil.copytree(REPOSITORY, source, ignore=shutil.ignore_patterns(
        ".git", "build", "runs", "*.egg-info", "__pycache__", ".*_cache", ".benchmarks"))
    subprocess.run([str(python), "-m", "pip", "install", "--no-deps", "--quiet",
                    str(source)], check=True, cwd=tmp_path, timeout=600)
    located = subprocess.run([str(python), "-c", "import fastrot.fmu as f; print(f._source_directories()[0])"],
                             capture_output=True, text=True, cwd=tmp_path, check=True).stdout.strip()
    assert str(environment) in located and "csrc" in located
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    env["FASTROT_CACHE_DIR"] = str(tmp_path / "cache")
    completed = subprocess.run([str(environment / "bin" / "fastrot"), "fmu", "build", "--fmi-version", "3",
                                "--output", str(tmp_path / "installed.fmu")], capture_output=True, text=True,
                               cwd=tmp_path, env=env, timeout=300)
    assert completed.returncode == 0, completed.stderr
    assert validate_fmu(str(tmp_path / "installed.fmu")) == []
    # the sensor model's C source travelled too (site-packages has no sensors/ beside fastrot/)
    sampled = subprocess.run([str(python), "-c", "from fastrot.sensors import SensorModel, ideal_config; from fastrot.plant import Truth; "
                              "print(SensorModel(ideal_config(), seed=1, imu_rate_hz=200.0).sample(Truth()).accel[2])"],
                             capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert sampled.returncode == 0, sampled.stderr
    assert float(sampled.stdout) == -9.80665  # an ideal chip reads the truth
    # and so did the controller's (controller/ is not beside fastrot/ either)
    commanded = subprocess.run([str(python), "-c", "import numpy as np; from fastrot.controller import Controller; "
                                "print(Controller().update(0.0, 'manual', np.eye(3), np.zeros(3), 20.0, (2.0, -0.5, 0.0)))"],
                               capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert commanded.returncode == 0, commanded.stderr
    assert commanded.stdout.strip() == "(1.0, -0.5, 0.0)"  # the stick, clipped to the surfaces' range
    # the scenarios and campaigns travelled too, and the campaign package: found by name, far from the checkout
    listed = subprocess.run([str(environment / "bin" / "fastrot"), "list"], capture_output=True, text=True,
                            cwd=tmp_path, env=env, timeout=120)
    assert listed.returncode == 0, listed.stderr
    assert "rolling_dive " in listed.stdout and "rolling_dive_envelope" in listed.stdout
    loaded = subprocess.run([str(python), "-c", "from fastrot.campaign import load_campaign; from fastrot.catalog import resolve; "
                             "c = load_campaign(resolve('rolling_dive_envelope', 'campaigns')); print(c.scenario_path)"],
                            capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert loaded.returncode == 0, loaded.stderr
    assert str(environment) in loaded.stdout and "data/scenarios/rolling_dive.toml" in loaded.stdout


def test_a_damaged_cached_build_is_built_again_not_loaded(tmp_path):
    """A truncated shared library (SIGBUS when loaded) or a garbage FMU in the cache is found by its
    recorded digest and rebuilt; the run never sees it."""
    env = {**os.environ, "FASTROT_CACHE_DIR": str(tmp_path / "cache")}
    script = ("from fastrot import fmu; from fastrot.sensors import SensorModel, ideal_config; from fastrot.plant import Truth; "
              "print(fmu.build(2)); print(fmu.build_sensor_library()); "
              "print(SensorModel(ideal_config(), seed=1, imu_rate_hz=200.0).sample(Truth()).accel[2])")
    first = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr
    fmu_path, library, _ = first.stdout.split()
    Path(library).write_bytes(Path(library).read_bytes()[:4096])  # a build cut short
    Path(fmu_path).write_bytes(b"not a zip at all")
    second = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert second.returncode == 0, second.stderr
    assert second.stdout.split() == first.stdout.split()  # the same paths, whole again, and the same reading
    assert validate_fmu(fmu_path) == []
    for path in (fmu_path, library):
        recorded = Path(path + ".sha256").read_text().strip()
        assert recorded == hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_a_cache_that_cannot_be_written_falls_back_to_a_temporary_one_with_a_warning(tmp_path):
    env = {key: value for key, value in os.environ.items() if key != "FASTROT_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = "/proc/fastrot-cannot-be-here"  # not writable, even by root
    completed = subprocess.run([sys.executable, "-m", "fastrot", "fmu", "build", "--output", str(tmp_path / "x.fmu")],
                               capture_output=True, text=True, env=env, timeout=300)
    assert completed.returncode == 0, completed.stderr
    assert "the build cache /proc/fastrot-cannot-be-here/fastrot cannot be written" in completed.stderr
    assert "Traceback" not in completed.stderr
    assert validate_fmu(str(tmp_path / "x.fmu")) == []


def test_extraction_folders_of_dead_processes_are_removed_and_live_ones_kept(tmp_path):
    """A process killed outright leaves its FMU extraction folder behind; the next process removes it,
    and never one whose owner still runs."""
    from fastrot.estimator import EXTRACTION_PREFIX, remove_stale_extractions

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale, live, unowned = (tmp_path / f"{EXTRACTION_PREFIX}{name}" for name in ("stale", "live", "unowned"))
    for folder in (stale, live, unowned):
        (folder / "binaries").mkdir(parents=True)
    (stale / "owner.pid").write_text(f"{dead.pid}\n")
    (live / "owner.pid").write_text(f"{os.getpid()}\n")
    assert remove_stale_extractions(str(tmp_path)) == [str(stale)]
    assert not stale.exists() and live.exists() and unowned.exists()
