"""C sources compiled once into shared libraries in the kernel cache (material kernels, element loops, the
KKT solver entry points).

:func:`shared_library` writes the source beside the library, compiles it with ``$CC`` (default ``gcc``) into a
temporary file and renames it into place, so processes compiling the same source at once never load a
half-written library.  The file name carries a digest of the source, the flags and ``key`` (e.g. the CPU of
code built with ``-march=native``).  Errors (no compiler, no writable cache) propagate to the caller, which
decides on its fallback.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
from pathlib import Path


def cache_dir() -> Path:
    """``$CARDIAC_NLP_CACHE/kernels`` (default ``~/.cache/cardiac-nlp/kernels``), created if missing."""
    d = Path(os.environ.get("CARDIAC_NLP_CACHE", Path.home() / ".cache" / "cardiac-nlp")) / "kernels"
    d.mkdir(parents=True, exist_ok=True)
    return d


def shared_library(source: str, stem: str, flags: list[str], key: str = "", libraries: list[str] = ()) -> Path:
    """The path of ``source`` compiled with ``flags`` (plus ``-shared -fPIC`` and ``libraries``), built once."""
    digest = hashlib.sha1((source + " ".join(flags) + key).encode()).hexdigest()[:16]
    so = cache_dir() / f"{stem}_{digest}.so"
    if not so.exists():
        c_file = so.with_suffix(".c")
        c_file.write_text(source)
        tmp = so.with_suffix(f".{os.getpid()}.tmp")
        subprocess.run([os.environ.get("CC", "gcc"), *flags, "-shared", "-fPIC", "-o", str(tmp), str(c_file),
                        *libraries], check=True, capture_output=True)
        os.replace(tmp, so)
    return so
