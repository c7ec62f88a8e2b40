"""Build the DcmEstimator FMU (FMI 2.0 or 3.0 Co-Simulation) from the project's C sources.

`build(fmi_version)` generates both interface files from the variable table (fmu_src/variables.py),
compiles the estimator core and the FMI glue with the system C compiler against the FMI headers
shipped inside the installed fmpy package, and packs the FMU, sources included (so `fmpy compile`
can rebuild it). The importer-side libraries the co-simulation drives (fmu_src/fmi2_bank.c, the
sensor model of sensors/, the loop's steps of loop/, telemetry's framing of mavlink/) are compiled
the same way. Builds are cached by a
hash of everything that goes into them.

The C sources are found in the source checkout (editable installs, running from the repository)
or inside the installed package (`pip install .` puts them under fastrot/csrc/).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import importlib.util
import itertools
import os
import sys
import shlex
import shutil
import subprocess
import tempfile
import types
import zipfile
from pathlib import Path

import fmpy

MODEL_IDENTIFIER = "DcmEstimator"
FMI_VERSIONS = (2, 3)

# -fvisibility=hidden keeps the core's dcm_* symbols private; the FMI headers mark the fmi2*/fmi3*
# entry points visible. -lm: the core needs libm, and a binary that does not name it only loads
# into processes that already have it (measured).
COMPILE_FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall", "-Wextra")
LINK_LIBRARIES = ("-lm",)
BANK_LINK_LIBRARIES = ("-pthread",)  # the bank's worker thread

_CORE_SOURCES = ("dcm_estimator.c", "dcm_estimator.h")
_GLUE_SOURCES = ("model.c", "model.h", "fmu_variable.h")
_GLUE_BY_VERSION = {2: "fmi2_glue.c", 3: "fmi3_glue.c"}
_TABLE_FILES = ("variables.py", "generate.py")
_GENERATED_HEADER = "fmu_variables.h"
_BANK_SOURCE = "fmi2_bank.c"  # importer-side helper, not part of the FMU
_SENSOR_SOURCES = ("sensor_model.c",)  # the co-simulation's sensor model, not part of the FMU
_LOOP_SOURCES = ("jsbsim_plant.c", "cosim_loop.c")  # the co-simulation loop's C side
_MAVLINK_SOURCES = ("mavlink_frame.c",)  # telemetry's packet framing
_CONTROLLER_SOURCES = ("stabilization.c",)  # the stabilization controller the co-simulation flies


class FmuBuildError(RuntimeError):
    """The FMU could not be built; the message says why in one line where it can."""


class CompilerNotFoundError(FmuBuildError):
    pass


def _source_directories() -> tuple[Path, Path]:
    """(estimator core directory, FMI glue directory): inside an installed wheel, or in the
    checkout next to the package (running from the repository, or an editable install)."""
    package = Path(__file__).resolve().parent
    for core, glue in ((package / "csrc" / "estimator", package / "csrc" / "fmu_src"),
                       (package.parent / "estimator", package.parent / "fmu_src")):
        if (core / _CORE_SOURCES[0]).is_file() and (glue / _GLUE_SOURCES[0]).is_file():
            return core, glue
    raise FmuBuildError("cannot find the estimator C sources (estimator/, fmu_src/) in the checkout "
                        "or the installed fastrot package")


def _load_generator(glue_directory: Path):
    """The interface generator (fmu_src/generate.py) and its table, loaded afresh from wherever
    the sources are, as a throw-away package: a cached module would build from a stale table."""
    package_name = f"_fastrot_fmu_src_{next(_load_counter)}"
    package = types.ModuleType(package_name)
    package.__path__ = [str(glue_directory)]
    sys.modules[package_name] = package
    try:
        spec = importlib.util.spec_from_file_location(f"{package_name}.generate", glue_directory / "generate.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
    finally:
        for name in [name for name in sys.modules if name.startswith(package_name)]:
            del sys.modules[name]
    return module


_load_counter = itertools.count()


def _compiler() -> list[str]:
    """The C compiler command: $CC if set, else the first of cc, gcc, clang on the PATH."""
    requested = os.environ.get("CC")
    if requested:
        command = shlex.split(requested)
        if not command or shutil.which(command[0]) is None:
            raise CompilerNotFoundError(f"no C compiler: CC={requested!r} is not an executable on the PATH")
        return command
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return [name]
    raise CompilerNotFoundError("no C compiler found (tried cc, gcc, clang); install one or set CC")


def _fmi_header_directory() -> Path:
    directory = Path(fmpy.__file__).parent / "c-code"
    if not (directory / "fmi2Functions.h").is_file():
        raise FmuBuildError(f"the FMI headers are missing from the installed fmpy ({directory})")
    return directory


def cache_directory() -> Path:
    """Where built FMUs are kept: $FASTROT_CACHE_DIR, else the user's cache directory; where that
    cannot be written (a read-only home), a temporary one for this process, said once on stderr."""
    if os.environ.get("FASTROT_CACHE_DIR"):
        wanted = Path(os.environ["FASTROT_CACHE_DIR"])
    else:
        wanted = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fastrot"
    return _writable_cache(wanted)


@functools.lru_cache(maxsize=None)
def _writable_cache(wanted: Path) -> Path:
    try:
        wanted.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=wanted):
            pass
        return wanted
    except OSError as error:
        fallback = Path(tempfile.mkdtemp(prefix="fastrot-cache-"))
        print(f"fastrot: warning: the build cache {wanted} cannot be written ({error.strerror or error}); "
              f"building into {fallback} for this run", file=sys.stderr)
        return fallback


def _platform_directory(fmi_version: int) -> str:
    return fmpy.platform if fmi_version == 2 else fmpy.platform_tuple


def _build_key(fmi_version: int, compiler: list[str], files: list[Path]) -> str:
    digest = hashlib.sha256()
    for part in (str(fmi_version), " ".join(compiler), " ".join(COMPILE_FLAGS + LINK_LIBRARIES),
                 fmpy.__version__):
        digest.update(part.encode() + b"\0")
    for path in files:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:20]


def build(fmi_version: int = 2, output: str | os.PathLike | None = None) -> Path:
    """Build DcmEstimator.fmu for FMI `fmi_version` (2 or 3) and return its path: the cached
    FMU, or a copy at `output` (a file path, or an existing directory to put it in)."""
    if fmi_version not in FMI_VERSIONS:
        raise FmuBuildError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    core, glue = _source_directories()
    compiler = _compiler()
    source_paths = ([core / name for name in _CORE_SOURCES] + [glue / name for name in _GLUE_SOURCES]
                    + [glue / _GLUE_BY_VERSION[fmi_version]])
    key = _build_key(fmi_version, compiler, source_paths + [glue / name for name in _TABLE_FILES])
    cached = cache_directory() / "fmu" / f"fmi{fmi_version}-{key}" / f"{MODEL_IDENTIFIER}.fmu"
    if not _cached(cached):
        _build_into(cached, fmi_version, compiler, source_paths, _load_generator(glue))
    if output is None:
        return cached
    destination = Path(output)
    if destination.is_dir() or str(output).endswith(("/", os.sep)):
        destination = destination / f"{MODEL_IDENTIFIER}.fmu"
    try:
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(cached, destination)
    except OSError as error:  # a read-only folder, a full disk, /dev/full, a path under a file
        raise FmuBuildError(f"--output {output}: cannot write the FMU there: {error.strerror or error}") from None
    return destination


def _run_compiler(command: list[str], what: str) -> None:
    try:
        result = subprocess.run(command, capture_output=True, text=True)
    except OSError as error:
        raise CompilerNotFoundError(f"cannot run the C compiler {command[0]!r}: {error.strerror}") from None
    if result.returncode != 0:
        raise FmuBuildError(f"compiling {what} failed ({' '.join(command)}):\n{result.stderr.strip()}")


def build_bank() -> Path:
    """The shared library of fmu_src/fmi2_bank.c (fastrot.estimator.EstimatorBank steps several
    FMI 2 instances with it), compiled like the FMU and cached the same way."""
    _, glue = _source_directories()
    return _build_library([glue / _BANK_SOURCE], "fastrot_bank", "the estimator bank",
                          [f"-I{_fmi_header_directory()}"], BANK_LINK_LIBRARIES)


def build_sensor_library() -> Path:
    """The shared library of sensors/sensor_model.c (fastrot.sensors.SensorModel samples with
    it), compiled like the FMU and cached the same way."""
    return _build_library(_project_sources("sensors", _SENSOR_SOURCES), "fastrot_sensors", "the sensor model", [], ())


def build_controller_library() -> Path:
    """The shared library of controller/stabilization.c (fastrot.controller.Controller, and the
    co-simulation loop's controller ticks), compiled like the FMU and cached the same way."""
    return _build_library(_project_sources("controller", _CONTROLLER_SOURCES), "fastrot_controller",
                          "the stabilization controller", [], ())


def build_loop_library() -> Path:
    """The shared library of loop/ (JSBSim stepped from C, fastrot.glider; the co-simulation's
    steps, fastrot.cosim), compiled like the FMU and cached the same way."""
    return _build_library(_project_sources("loop", _LOOP_SOURCES), "fastrot_loop", "the co-simulation loop", [], ())


@functools.cache
def loop_library() -> ctypes.PyDLL:
    """build_loop_library(), loaded once. A PyDLL: its calls keep the GIL, as JSBSim may log
    through Python while it steps."""
    return ctypes.PyDLL(str(build_loop_library()))


def build_mavlink_library() -> Path:
    """The shared library of mavlink/ (fastrot.mavlink frames telemetry packets with it), compiled
    like the FMU and cached the same way."""
    return _build_library(_project_sources("mavlink", _MAVLINK_SOURCES), "fastrot_mavlink", "the MAVLink framing",
                          [], ())


def _project_sources(folder: str, names: tuple[str, ...]) -> list[Path]:
    """The C sources `names` of the project folder `folder`: inside an installed wheel
    (fastrot/csrc/FOLDER), or in the checkout next to the package."""
    package = Path(__file__).resolve().parent
    for directory in (package / "csrc" / folder, package.parent / folder):
        if all((directory / name).is_file() for name in names):
            return [directory / name for name in names]
    raise FmuBuildError(f"cannot find the C sources of {folder}/ in the checkout or the installed fastrot package")


def _build_library(sources: list[Path], stem: str, what: str, include: list[str], link: tuple[str, ...]) -> Path:
    compiler = _compiler()
    key = _build_key(2, [*compiler, *include, *link], sources)
    library = cache_directory() / stem.removeprefix("fastrot_") / key / f"lib{stem}{fmpy.sharedLibraryExtension}"
    if _cached(library):
        return library
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent) as staging:
        built = Path(staging) / library.name
        command = [*compiler, *COMPILE_FLAGS, *include, *(str(source) for source in sources), "-o", str(built),
                   *LINK_LIBRARIES, *link]
        _run_compiler(command, what)
        _publish(built, library)
    return library


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _cached(target: Path) -> bool:
    """Whether `target` is a whole cached build: it matches the digest recorded beside it when it was
    built. A truncated or overwritten file (a full disk, a kill, a stray write) would crash whoever
    loads it (a truncated shared library with SIGBUS), so it is removed, to be built again."""
    if not target.is_file():
        return False
    if _matches_digest(target):
        return True
    with _publishing(target):  # builders publish under the same lock: this is no half-published build
        if target.is_file() and not _matches_digest(target):
            for path in (target, _digest_path(target)):  # a process that has it loaded keeps its copy
                path.unlink(missing_ok=True)
    return _cached(target) if target.is_file() else False


def _digest_path(target: Path) -> Path:
    return target.with_name(target.name + ".sha256")


def _matches_digest(target: Path) -> bool:
    try:
        return _digest_path(target).read_text().strip() == _digest(target)
    except OSError:
        return False


@contextlib.contextmanager
def _publishing(target: Path):
    import fcntl

    with open(target.parent / ".publish.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _publish(built: Path, target: Path) -> None:
    """Put a finished build at `target` unless a parallel builder got there first. Builds of one key
    are the same, and a process that has loaded the first one must never see it replaced: fmpy
    would unpack the new file for its next instance, and EstimatorBank refuses instances of two
    binaries (two `fastrot run` started together after a source change did exactly that). A hard
    link is created atomically or not at all."""
    with _publishing(target):
        if target.exists():
            return  # a parallel builder got there first
        digest = built.with_name(built.name + ".sha256")
        digest.write_text(_digest(built) + "\n")
        os.replace(digest, _digest_path(target))  # before the build itself: whole once seen
        os.link(built, target)


def _build_into(target: Path, fmi_version: int, compiler: list[str], source_paths: list[Path], generator) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as staging_name:
        staging = Path(staging_name)
        sources = staging / "sources"
        sources.mkdir()
        for path in source_paths:
            shutil.copyfile(path, sources / path.name)
        (sources / _GENERATED_HEADER).write_text(generator.c_header())
        compiled = sorted(path.name for path in source_paths if path.suffix == ".c")
        (staging / "modelDescription.xml").write_text(generator.model_description(fmi_version, compiled))
        if fmi_version == 3:
            (sources / "buildDescription.xml").write_text(generator.build_description(compiled))

        binary_directory = staging / "binaries" / _platform_directory(fmi_version)
        binary_directory.mkdir(parents=True)
        binary = binary_directory / (MODEL_IDENTIFIER + fmpy.sharedLibraryExtension)
        command = [*compiler, *COMPILE_FLAGS, f"-I{sources}", f"-I{_fmi_header_directory()}",
                   *(str(sources / name) for name in compiled), "-o", str(binary), *LINK_LIBRARIES]
        _run_compiler(command, "the FMU")

        packed = staging / f"{MODEL_IDENTIFIER}.fmu"
        with zipfile.ZipFile(packed, "w", zipfile.ZIP_DEFLATED) as archive:
            for path in sorted(staging.rglob("*")):
                if path.is_file() and path != packed:
                    archive.write(path, path.relative_to(staging).as_posix())
        _publish(packed, target)  # parallel builders never see a half-written FMU
