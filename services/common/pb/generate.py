"""Generate the committed Python stubs for ``proto/robocritic/v1/*.proto`` into ``services/common/pb/``.

Regenerate (from the repository root, project venv active) after editing any ``.proto`` file::

    python -m services.common.pb.generate

Verify that the committed stubs match the current protos (exit status 1 and the stale files named if not)::

    python -m services.common.pb.generate --check

What it does: runs ``grpc_tools.protoc`` (``--python_out``, ``--pyi_out``, ``--grpc_python_out``) into a temp
dir, rewrites protoc's top-level ``from robocritic.v1 import ...`` into
``from services.common.pb.robocritic.v1 import ...`` (so the stubs import without ``sys.path`` hacks),
drops the empty ``*_pb2_grpc.py`` files protoc emits for protos without a service, adds ``__init__.py``
files and a provenance header, and writes the result under ``services/common/pb/robocritic/``
(removing generated files whose proto is gone).

``--check`` ignores the lines that only stamp the generator's version (protobuf gencode version, grpcio
version), so a different patch release of grpcio-tools does not count as stale; ``--strict`` compares
byte for byte. The committed stubs need a runtime ``protobuf`` >= the gencode version and ``grpcio`` >=
``GRPC_GENERATED_VERSION`` recorded in them.
"""

from __future__ import annotations

import argparse
import difflib
import re
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path

PB_DIR = Path(__file__).resolve().parent
REPO_ROOT = PB_DIR.parents[2]
PROTO_ROOT = REPO_ROOT / "proto"
PROTO_PACKAGE = "robocritic/v1"
PY_PACKAGE = "services.common.pb"
GENERATED_SUBDIR = "robocritic"  # everything under PB_DIR / GENERATED_SUBDIR is owned by this script
REGENERATE_COMMAND = "python -m services.common.pb.generate"

_HEADER = f"# Generated from {{source}} by `{REGENERATE_COMMAND}`. DO NOT EDIT.\n"
_INIT_TEXT = f'"""Generated protobuf/gRPC stubs. Regenerate with `{REGENERATE_COMMAND}`."""\n'

# protoc/grpc emit these as absolute top-level imports of the proto package.
_IMPORT_RE = re.compile(r"^(\s*)(from|import) robocritic\.v1(\b)", re.MULTILINE)
_MODULE_NAME_RE = re.compile(r"'robocritic\.v1\.(\w+_pb2)'")

# Lines that only record which generator produced the file (normalised away unless --strict).
_VERSION_PATTERNS = (
    re.compile(r"^# Protobuf Python Version: .*$", re.MULTILINE),
    re.compile(
        r"(ValidateProtobufRuntimeVersion\(\s*_runtime_version\.Domain\.PUBLIC,)\s*\d+,\s*\d+,\s*\d+,\s*'[^']*',"
    ),
    re.compile(r"^GRPC_GENERATED_VERSION = '[^']*'$", re.MULTILINE),
)


class GenerationError(RuntimeError):
    """protoc failed or the proto tree is not where it should be."""


def proto_files(proto_root: Path = PROTO_ROOT) -> list[Path]:
    files = sorted((proto_root / PROTO_PACKAGE).glob("*.proto"))
    if not files:
        raise GenerationError(f"no .proto files under {proto_root / PROTO_PACKAGE}")
    return files


def _run_protoc(proto_root: Path, protos: Iterable[Path], out: Path) -> None:
    import grpc_tools
    from grpc_tools import protoc

    well_known = Path(grpc_tools.__file__).resolve().parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{proto_root}",
        f"-I{well_known}",
        f"--python_out={out}",
        f"--pyi_out={out}",
        f"--grpc_python_out={out}",
        *(str(p) for p in protos),
    ]
    rc = protoc.main(args)
    if rc != 0:
        raise GenerationError(f"protoc failed with exit status {rc}: {' '.join(args[1:])}")


def _postprocess(rel: str, text: str) -> str:
    text = _IMPORT_RE.sub(rf"\1\2 {PY_PACKAGE}.robocritic.v1\3", text)
    # The module name protobuf records as the message classes' __module__.
    text = _MODULE_NAME_RE.sub(rf"'{PY_PACKAGE}.robocritic.v1.\1'", text)
    stem = Path(rel).name.split("_pb2")[0]
    return _HEADER.format(source=f"proto/{PROTO_PACKAGE}/{stem}.proto") + text


def generate_sources(proto_root: Path = PROTO_ROOT) -> dict[str, str]:
    """Return ``{path relative to services/common/pb: file text}`` for every generated file."""
    protos = proto_files(proto_root)
    with tempfile.TemporaryDirectory(prefix="robocritic-protoc-") as tmp:
        out = Path(tmp)
        _run_protoc(proto_root, protos, out)
        result: dict[str, str] = {}
        for path in sorted(out.rglob("*")):
            if not path.is_file():
                continue
            rel = path.relative_to(out).as_posix()
            text = path.read_text(encoding="utf-8")
            if rel.endswith("_pb2_grpc.py") and "Stub" not in text:
                continue  # protoc emits a version check only, for protos that declare no service
            result[rel] = _postprocess(rel, text)
    if not result:
        raise GenerationError("protoc produced no files")
    for pkg in (GENERATED_SUBDIR, PROTO_PACKAGE):
        result[f"{pkg}/__init__.py"] = _INIT_TEXT
    return dict(sorted(result.items()))


def committed_files(out_dir: Path = PB_DIR) -> dict[str, str]:
    root = out_dir / GENERATED_SUBDIR
    if not root.is_dir():
        return {}
    return {
        p.relative_to(out_dir).as_posix(): p.read_text(encoding="utf-8")
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.suffix in (".py", ".pyi") and "__pycache__" not in p.parts
    }


def normalize(text: str) -> str:
    """Blank out the generator-version stamps so only proto-driven content is compared."""
    text = _VERSION_PATTERNS[0].sub("# Protobuf Python Version: <normalized>", text)
    text = _VERSION_PATTERNS[1].sub(r"\1 <normalized>,", text)
    return _VERSION_PATTERNS[2].sub("GRPC_GENERATED_VERSION = '<normalized>'", text)


def stale_files(
    out_dir: Path = PB_DIR, proto_root: Path = PROTO_ROOT, *, strict: bool = False
) -> list[tuple[str, str]]:
    """Compare the stubs under ``out_dir`` with what the protos under ``proto_root`` generate now.

    Returns ``[(relative path, reason)]``, empty when everything is current.
    """
    expected = generate_sources(proto_root)
    actual = committed_files(out_dir)
    problems: list[tuple[str, str]] = []
    for rel, text in expected.items():
        if rel not in actual:
            problems.append((rel, "missing"))
            continue
        a, e = (actual[rel], text) if strict else (normalize(actual[rel]), normalize(text))
        if a != e:
            diff = difflib.unified_diff(
                a.splitlines(), e.splitlines(), "committed", "generated", n=0, lineterm=""
            )
            first = next((ln for ln in list(diff)[2:] if ln[:1] in "+-"), "")
            problems.append((rel, f"differs from generated output (first change: {first[:120]!r})"))
    for rel in actual:
        if rel not in expected:
            problems.append((rel, "no longer generated by any proto (delete it)"))
    return problems


def write(out_dir: Path = PB_DIR, proto_root: Path = PROTO_ROOT) -> list[str]:
    """Regenerate into ``out_dir``; returns the paths written or removed."""
    expected = generate_sources(proto_root)
    changed: list[str] = []
    for rel in committed_files(out_dir):
        if rel not in expected:
            (out_dir / rel).unlink()
            changed.append(f"removed {rel}")
    for rel, text in expected.items():
        dest = out_dir / rel
        if dest.is_file() and dest.read_text(encoding="utf-8") == text:
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(text, encoding="utf-8")
        changed.append(f"wrote {rel}")
    return changed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.common.pb.generate",
        description="Generate (or --check) the robocritic protobuf/gRPC Python stubs.",
    )
    parser.add_argument("--check", action="store_true", help="exit 1 if committed stubs are stale")
    parser.add_argument("--strict", action="store_true", help="with --check: compare version stamps too")
    parser.add_argument("--out", type=Path, default=PB_DIR, help="stub root (default: services/common/pb)")
    parser.add_argument("--proto-root", type=Path, default=PROTO_ROOT, help="proto include root")
    args = parser.parse_args(argv)
    try:
        if args.check:
            problems = stale_files(args.out, args.proto_root, strict=args.strict)
            if problems:
                for rel, reason in problems:
                    print(f"stale: {args.out / rel}: {reason}", file=sys.stderr)
                print(f"regenerate with: {REGENERATE_COMMAND}", file=sys.stderr)
                return 1
            print(f"protobuf stubs under {args.out} are up to date")
            return 0
        for line in write(args.out, args.proto_root) or ["stubs already up to date"]:
            print(line)
        return 0
    except GenerationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
