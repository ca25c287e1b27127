"""Build the native FMUs: the vehicle, guideway, UTM-01 and PID units in our own C, no Python inside.

A native FMU has the Python FMU's interface, variable for variable: its modelDescription.xml is
the Python FMU's (built first by ``fmus.build``), with ``needsExecutionTool="false"``, its own
GUID and the list of its C sources; the C layer gets the same variable table, generated from
that XML into ``maglev_fmu_variables.h`` (:func:`variables_header`), and finds every variable by
name when it is instantiated. The equations are the C twins of the model modules
(``fmus/<unit>/*.c`` beside the ``.py`` files, over the shared FMI layer
``fmus/native/maglev_fmu_support.c``; docs/native_fmus.md maps them to the equations).

Each FMU carries a binary per platform that a cross compiler here can build: linux64 with the
system C compiler (``cc``), win64 with mingw-w64 (``x86_64-w64-mingw32-gcc``, Debian's package
``mingw-w64``), darwin64 (macOS on Intel, untested: no Mac here) with zig (the Python package
``ziglang``); a platform whose compiler is missing is left out and said so. The sources travel
in ``sources/`` (FMI's source-code FMU), so an importer can rebuild them for another platform.

Use ``maglev build`` (which builds both kinds) or ``python -m fmus.native.build [--out DIR]``.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree as ET

from fmus import build as python_build

HERE = Path(__file__).resolve().parent
FMUS = HERE.parent
FMI2_HEADERS = HERE / "fmi2"
LAYER = (HERE / "maglev_fmu_support.c", HERE / "maglev_fmu_support.h")
CHANNELS = (HERE / "maglev_fmu_channels.c", HERE / "maglev_fmu_channels.h")
VARIABLES_HEADER = "maglev_fmu_variables.h"
COMPILE_TIMEOUT_S = 300.0
C_FLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra"]
GENERATION_TOOL = "maglev-cosim native FMUs (C99)"


@dataclass(frozen=True)
class NativeSpec:
    """One native FMU: the Python FMU whose interface it has, and its C sources."""

    key: str  # key of fmus.build.SPECS
    folder: Path  # the unit's folder: its *.c and *.h (beside the Python model)
    shared: tuple[Path, ...] = LAYER

    @property
    def name(self) -> str:
        return python_build.SPECS[self.key].name

    @property
    def sources(self) -> list[Path]:
        """Every C file and header of this FMU, in a fixed order."""
        own = sorted(self.folder.glob("*.c")) + sorted(self.folder.glob("*.h"))
        return [*self.shared, *own]

    @property
    def data(self) -> tuple[tuple[Path, str], ...]:
        return python_build.SPECS[self.key].data


SPECS: dict[str, NativeSpec] = {
    "vehicle": NativeSpec("vehicle", FMUS / "vehicle"),
    "guideway": NativeSpec("guideway", FMUS / "guideway"),
    "controller": NativeSpec("controller", FMUS / "controller", LAYER + CHANNELS),
    "pid_controller": NativeSpec("pid_controller", FMUS / "controller_pid", LAYER + CHANNELS),
}


# --- platforms and their compilers ------------------------------------------------------------
@dataclass(frozen=True)
class Platform:
    name: str  # FMI 2.0 binaries/ folder
    suffix: str  # shared library
    compilers: tuple[tuple[str, ...], ...]  # candidates, the first found is used
    flags: tuple[str, ...]


ZIG_CC = ("ziglang", "cc")  # zig's C compiler from the Python package ziglang: python -m ziglang cc
PLATFORMS = (
    Platform("linux64", ".so", (("cc",), ("gcc",), ("clang",)), ("-fPIC", "-fvisibility=hidden", "-shared")),
    Platform("win64", ".dll", (("x86_64-w64-mingw32-gcc",),), ("-shared", "-static-libgcc")),
    # macOS on Intel (FMI 2.0 darwin64), cross-compiled by zig: built, but no Mac here runs it
    Platform("darwin64", ".dylib", ((*ZIG_CC, "-target", "x86_64-macos"),), ("-fPIC", "-fvisibility=hidden", "-shared")),
)
UNTESTED_PLATFORMS = ("darwin64",)


def compiler(platform: Platform) -> list[str] | None:
    """The command of the first compiler of ``platform`` found here (``CC`` for linux64)."""
    if platform.name == "linux64" and os.environ.get("CC"):
        cc = shlex.split(os.environ["CC"])
        if shutil.which(cc[0]):
            return cc
    for candidate in platform.compilers:
        if candidate[: len(ZIG_CC)] == ZIG_CC:
            if importlib.util.find_spec("ziglang") is not None:
                return [sys.executable, "-m", *candidate]
        elif shutil.which(candidate[0]):
            return list(candidate)
    return None


# --- the model description and the variable table ---------------------------------------------
def native_guid(python_xml: bytes, sources: list[Path]) -> str:
    """A GUID that changes with the interface and with any C source (the binary checks it)."""
    h = hashlib.sha256(python_xml)
    for path in sources:
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return "{" + str(uuid.UUID(bytes=h.digest()[:16], version=5)) + "}"


def model_description(python_xml: bytes, guid: str, source_names: list[str]) -> bytes:
    """The Python FMU's modelDescription.xml as the native FMU's: no execution tool, its own GUID
    and generation tool, and its C sources listed (a source-code FMU as well)."""
    root = ET.fromstring(python_xml)
    root.set("guid", guid)
    root.set("generationTool", GENERATION_TOOL)
    cs = root.find("CoSimulation")
    cs.set("needsExecutionTool", "false")
    for old in cs.findall("SourceFiles"):
        cs.remove(old)
    files = ET.SubElement(cs, "SourceFiles")
    for name in source_names:
        if name.endswith(".c"):
            ET.SubElement(files, "File", name=name)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


_TYPES = {"Real": "VAR_REAL", "Integer": "VAR_INTEGER", "Boolean": "VAR_BOOLEAN", "String": "VAR_STRING"}
_CAUSALITIES = {"parameter": "CAUSALITY_PARAMETER", "input": "CAUSALITY_INPUT", "output": "CAUSALITY_OUTPUT"}


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def variables_header(xml: bytes) -> str:
    """``maglev_fmu_variables.h``: the model identifier, the GUID and every variable of ``xml``
    (value reference, name, type, causality, start value) for the C layer."""
    root = ET.fromstring(xml)
    ident = root.find("CoSimulation").get("modelIdentifier")
    rows = []
    for sv in root.find("ModelVariables"):
        (typ,) = [child for child in sv if child.tag in _TYPES]
        start = typ.get("start")
        rows.append(
            f"    {{{sv.get('valueReference')}u, {_c_string(sv.get('name'))}, {_TYPES[typ.tag]}, "
            f"{_CAUSALITIES.get(sv.get('causality'), 'CAUSALITY_OTHER')}, {'NULL' if start is None else _c_string(start)}}},"
        )
    return "\n".join(
        [
            "/* Generated by fmus/native/build.py from the Python FMU's modelDescription.xml: do not edit. */",
            "#ifndef MAGLEV_FMU_VARIABLES_H",
            "#define MAGLEV_FMU_VARIABLES_H",
            f"#define MODEL_IDENTIFIER {_c_string(ident)}",
            f"#define MODEL_GUID {_c_string(root.get('guid'))}",
            f"#define N_MODEL_VARIABLES {len(rows)}",
            "static const VariableInfo MODEL_VARIABLES[N_MODEL_VARIABLES] = {",
            *rows,
            "};",
            "#endif",
            "",
        ]
    )


# --- building ---------------------------------------------------------------------------------
def compile_binary(platform: Platform, sources: list[Path], include: list[Path], out: Path, extra: tuple[str, ...] = ()) -> str:
    """Compile ``sources`` into the shared library ``out`` for ``platform``; "" or why not."""
    cc = compiler(platform)
    if cc is None:
        return f"no {platform.name} compiler ({' or '.join(c[0] for c in platform.compilers)})"
    cmd = [*cc, *C_FLAGS, *platform.flags, *extra, *(f"-I{p}" for p in include), "-o", str(out)]
    cmd += [str(s) for s in sources if s.suffix == ".c"] + ["-lm"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{shlex.join(cmd)}: {exc}"
    if proc.returncode != 0:
        what = f"compiling the native {out.stem} for {platform.name} failed"
        raise RuntimeError(f"{what}:\n{shlex.join(cmd)}\n{proc.stderr.strip()}")
    return ""


def build_fmu(key: str, out_dir: Path, python_fmu: Path | None = None, platforms: tuple[str, ...] | None = None) -> Path:
    """Build the native FMU ``key`` into ``out_dir`` from the interface of its Python FMU
    (``python_fmu``, built if missing or stale); returns its path. Raises RuntimeError when
    the linux64 binary cannot be compiled; other platforms without a compiler are left out
    (:func:`missing_platforms` says which)."""
    spec = SPECS[key]
    if python_fmu is None:
        python_fmu = python_build.ensure_fmus(keys=[key])[key]
    with zipfile.ZipFile(python_fmu) as z:
        python_xml = z.read("modelDescription.xml")
    sources = spec.sources
    guid = native_guid(python_xml, sources)
    xml = model_description(python_xml, guid, [s.name for s in sources])
    ident = ET.fromstring(xml).find("CoSimulation").get("modelIdentifier")
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{spec.name}.fmu"
    with tempfile.TemporaryDirectory(prefix=f"native_{spec.name}_") as tmp:
        src = Path(tmp) / "sources"
        src.mkdir()
        for path in sources:
            shutil.copy2(path, src / path.name)
        shutil.copy2(FMI2_HEADERS / "fmi2Functions.h", src)
        shutil.copy2(FMI2_HEADERS / "fmi2FunctionTypes.h", src)
        shutil.copy2(FMI2_HEADERS / "fmi2TypesPlatform.h", src)
        (src / VARIABLES_HEADER).write_text(variables_header(xml), encoding="utf-8")
        files: dict[str, bytes] = {"modelDescription.xml": xml}
        for platform in PLATFORMS:
            if platforms is not None and platform.name not in platforms:
                continue
            binary = Path(tmp) / f"{ident}{platform.suffix}"
            why = compile_binary(platform, sorted(src.glob("*.c")), [src], binary)
            if why:
                if platform.name == "linux64":
                    raise RuntimeError(f"cannot build the native {spec.name}: {why}")
                continue
            files[f"binaries/{platform.name}/{binary.name}"] = binary.read_bytes()
        for path in sorted(src.iterdir()):
            files[f"sources/{path.name}"] = path.read_bytes()
        for file, folder in spec.data:
            files[f"resources/{folder}/{file.name}"] = file.read_bytes()
        partial = target.with_name(f".{target.name}.{os.getpid()}.part")
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
            for name, data in files.items():
                info = zipfile.ZipInfo(name, date_time=(2026, 1, 1, 0, 0, 0))
                info.external_attr = (0o755 if name.startswith("binaries/") else 0o644) << 16
                info.compress_type = zipfile.ZIP_DEFLATED
                z.writestr(info, data)
        os.replace(partial, target)
    return target


def missing_platforms() -> dict[str, str]:
    """Platforms whose compiler is missing here: name -> what to install."""
    what = {"darwin64": "the Python package ziglang", "win64": "mingw-w64 (x86_64-w64-mingw32-gcc)"}
    return {p.name: what.get(p.name, "cc") for p in PLATFORMS if compiler(p) is None}


def default_out_dir() -> Path:
    """``native/`` inside the Python FMUs' folder (``build/fmus/native`` in a checkout)."""
    return python_build.default_out_dir() / "native"


def fmu_paths(out_dir: Path | None = None, keys: tuple[str, ...] | list[str] | None = None) -> dict[str, Path]:
    out = Path(out_dir) if out_dir is not None else default_out_dir()
    return {key: out / f"{SPECS[key].name}.fmu" for key in (keys or list(SPECS))}


def is_stale(fmu: Path, key: str) -> bool:
    """True if the native FMU is missing or older than its C sources, data or this script."""
    if not fmu.is_file():
        return True
    built = fmu.stat().st_mtime
    spec = SPECS[key]
    inputs = [*spec.sources, Path(__file__).resolve(), *(f for f, _ in spec.data), *python_build.SPECS[key].sources]
    return any(path.stat().st_mtime > built for path in inputs if path.exists())


def ensure_fmus(out_dir: Path | str | None = None, keys: tuple[str, ...] | list[str] = python_build.CORE_FMUS) -> dict[str, Path]:
    """Paths of the native FMUs ``keys``, building those missing or older than their sources
    (once on a machine, however many processes ask at once: :func:`fmus.build.machine_lock`)."""
    paths = fmu_paths(Path(out_dir) if out_dir is not None else None, keys)
    if not any(is_stale(path, key) for key, path in paths.items()):
        return paths
    with python_build.machine_lock(next(iter(paths.values())).parent / python_build.BUILD_LOCK_FILE):
        stale = [key for key, path in paths.items() if is_stale(path, key)]
        if stale:
            print(
                f"maglev: building native FMUs {', '.join(stale)} into {paths[stale[0]].parent} ...", file=sys.stderr, flush=True
            )
            python = python_build.ensure_fmus(keys=stale)
            for key in stale:
                build_fmu(key, paths[key].parent, python[key])
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fmus.native.build", description=__doc__.splitlines()[0])
    parser.add_argument("--out", help=f"output folder (default {default_out_dir()})")
    parser.add_argument("--only", nargs="+", choices=list(SPECS), help="build only these FMUs")
    parser.add_argument("--platform", nargs="+", choices=[p.name for p in PLATFORMS], help="build only these platforms")
    args = parser.parse_args(argv)
    out = Path(args.out) if args.out else default_out_dir()
    keys = args.only or list(SPECS)
    python = python_build.ensure_fmus(keys=keys)
    for key in keys:
        path = build_fmu(key, out, python[key], tuple(args.platform) if args.platform else None)
        print(f"{key}: {path}")
    for name, what in missing_platforms().items():
        print(f"note: no {name} binaries (install {what})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
