"""Render Jinja2 templates into FreeFEM programs and run them.

A rendered program is self-contained in its directory: the ``edp/*.idp`` macro
libraries it includes are copied beside it, and so is a ``freefem++.pref`` that
fixes Debian's broken load path (``/etc/freefem++.pref`` points to a directory
that does not exist). A user can therefore ``cd`` there and run ``FreeFem++ -nw
prog.edp`` by hand and get exactly what the CLI runs.

Programs report progress on stdout as lines ``PROGRESS key=value key=value ...``;
:func:`run` parses them and hands them to a callback. A failure becomes a
:class:`FreeFemError` naming the program, the line and FreeFEM's message.
"""

from __future__ import annotations

import contextlib
import fcntl
import filecmp
import os
import re
import shutil
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import jinja2

from .store import atomic_write_text, digest

PACKAGE_DIR = Path(__file__).resolve().parent
ROOT = PACKAGE_DIR.parent


def _source_dir(name: str) -> Path:
    """``templates/`` or ``edp/``: inside the installed package (a wheel carries them as
    ``cemgran/templates``, ``cemgran/edp``), else the checkout's top-level folder."""
    installed = PACKAGE_DIR / name
    return installed if installed.is_dir() else ROOT / name


TEMPLATE_DIR = _source_dir("templates")
EDP_DIR = _source_dir("edp")
# The project's own FreeFEM plugins: C++ sources in edp/plugin/, built on first use and
# copied beside every program that loads them.
PLUGIN_SOURCE_DIR = EDP_DIR / "plugin"


def _plugin_build_dir() -> Path:
    """Where plugins are built: ``$CEMGRAN_BUILD_DIR``, else ``build/freefem`` in a checkout,
    else ``$XDG_CACHE_HOME/cemgran/freefem`` (``~/.cache``) for an installed package.
    Builds are named by their source's hash, so checkouts of other versions can share it."""
    if os.environ.get("CEMGRAN_BUILD_DIR"):
        return Path(os.environ["CEMGRAN_BUILD_DIR"])
    if (ROOT / "pyproject.toml").is_file() and os.access(ROOT, os.W_OK):
        return ROOT / "build" / "freefem"
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "cemgran" / "freefem"


PLUGIN_BUILD_DIR = _plugin_build_dir()

# freefem++.pref accepts no comments: Debian's /etc/freefem++.pref points to a
# directory that does not exist (/usr/lib/ff++/4.9), these two lines fix it.
PREF_TEXT = (
    'loadpath += "/usr/lib/freefem++"\n'
    'includepath += "/usr/include/freefem++/idp"\n'
)

# FreeFEM's exit codes as seen on Debian bookworm.
EXIT_MEANING = {-11: "crash (segmentation fault)", -6: "abort", 1: "compile error",
                2: "plugin load error", 5: "mesher error", 6: "assertion failed",
                8: "runtime error", -9: "killed", 124: "timeout",
                125: "stopped at its memory limit"}
# The code run() gives a program it stopped for holding more memory than its limit.
EXIT_MEMORY_LIMIT = 125
# Seconds between two looks at the resident memory of a program with a memory limit: a
# paper-scale factorisation takes tens of seconds, and the memory grows with it.
MEMORY_POLL_S = 1.0


class FreeFemNotFound(RuntimeError):
    """FreeFem++ is not on the PATH."""


@dataclass
class FreeFemError(RuntimeError):
    """A FreeFEM program failed.

    Attributes
    ----------
    program : Path
        The ``.edp`` file that ran (its directory is kept for inspection).
    returncode : int
        FreeFEM's exit code.
    line : int or None
        Line of the program where FreeFEM stopped, when it says.
    message : str
        FreeFEM's own message.
    tail : str
        The last lines of its output.
    """

    program: Path
    returncode: int
    line: int | None
    message: str
    tail: str

    def __str__(self) -> str:
        where = f"{self.program}:{self.line}" if self.line else str(self.program)
        kind = EXIT_MEANING.get(self.returncode, "error")
        return (f"FreeFEM {kind} (exit {self.returncode}) at {where}: {self.message}\n"
                f"--- last output ---\n{self.tail}\n--- the run directory is kept: "
                f"{self.program.parent}")


def find_freefem() -> str:
    """The path of ``FreeFem++``, or :class:`FreeFemNotFound` with the fix."""
    exe = shutil.which("FreeFem++")
    if exe is None:
        raise FreeFemNotFound("FreeFem++ is not installed: run `make install` "
                              "(apt-get install freefem++ libfreefem++ libfreefem++-dev)")
    return exe


MUMPS_PLUGIN = Path("/usr/lib/freefem++/MUMPS_seq.so")

# glibc's allocator for FreeFEM: no mmap, no trimming. MUMPS allocates and frees its
# factors (about a gigabyte on the paper mesh) at every factorisation; by default glibc
# gives such blocks back to the kernel and the next factorisation page-faults them in
# again, zero-filled. Kept in the process instead: a factorisation and solve 4.4-4.8
# against 5.1-5.2 CPU-s, the process's system time 0.9 against 3.8 s, the same peak
# memory (benchmarks/bench_malloc.py). CEMGRAN_MALLOC=system keeps glibc's defaults.
MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(1 << 40)}


def blas_library(env: dict | None = None) -> str | None:
    """The BLAS that FreeFEM's MUMPS plugin loads, as a resolved path.

    MUMPS factorises its fronts in dense BLAS-3 kernels. Against OpenBLAS
    (``.../openblas-serial/libblas.so.3``), Debian's reference BLAS
    (``.../blas/libblas.so.3``) doubles the factorisation of a P2 elasticity matrix on a
    uniform 696k-dof rectangle (``benchmarks/bench_blas.py``); on the ``paper`` run's own
    matrices, whose fronts are smaller, the wave factorisations take 15-20 % longer and
    the loading 4 % more CPU.

    Parameters
    ----------
    env : dict, optional
        Extra environment variables (e.g. ``LD_LIBRARY_PATH``) for the lookup.

    Returns
    -------
    str or None
        The library file, or ``None`` when the plugin or ``ldd`` is missing.
    """
    if not MUMPS_PLUGIN.is_file() or shutil.which("ldd") is None:
        return None
    out = subprocess.run(["ldd", str(MUMPS_PLUGIN)], capture_output=True, text=True,
                         env=dict(os.environ, **(env or {}))).stdout
    m = re.search(r"^\s*libblas\.so\.3 => (\S+)", out, re.M)
    return os.path.realpath(m.group(1)) if m else None


def write_pref(directory: str | Path) -> Path:
    """Write the ``freefem++.pref`` that fixes Debian's load path into ``directory``."""
    return atomic_write_text(Path(directory) / "freefem++.pref", PREF_TEXT)


# What a string rendered into a program may hold: printable ASCII. A newline would end a
# comment and start code; FreeFEM's string literals have no escape for a quote or a
# backslash, so a literal holds neither (edp_literal).
_PRINTABLE = re.compile(r"[ -~]*")
_LITERAL_SAFE = re.compile(r"[ !#-\[\]-~]*")


class UnsafeTextError(ValueError):
    """A string that cannot be written into a FreeFEM program as it is."""


def _safe_output(value):
    """Jinja's finalize: every ``{{ ... }}`` of a template goes through here."""
    if isinstance(value, str) and not _PRINTABLE.fullmatch(value):
        raise UnsafeTextError(f"{value!r} cannot be written into a FreeFEM program: only "
                              "printable ASCII characters can (no newline, no control or "
                              "non-ASCII character)")
    return value


def environment() -> jinja2.Environment:
    """The Jinja2 environment: templates/ and edp/ on the search path, strict variables,
    and every rendered value checked by :func:`_safe_output`."""
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader([str(TEMPLATE_DIR), str(EDP_DIR)]),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        finalize=_safe_output,
    )


def edp_literal(value) -> str:
    """A Python value as a FreeFEM literal (reals keep full precision).

    Raises
    ------
    UnsafeTextError
        For a string with a quote, a backslash, or a character that is not printable
        ASCII: FreeFEM's literals cannot escape them, so none is ever written.
    """
    if isinstance(value, jinja2.Undefined):
        value._fail_with_undefined_error()  # a missing template variable is an error
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        if not _LITERAL_SAFE.fullmatch(value):
            raise UnsafeTextError(f"{value!r} cannot be a FreeFEM string literal: only "
                                  "printable ASCII without quotes or backslashes can")
        return '"' + value + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(edp_literal(v) for v in value) + "]"
    if hasattr(value, "item"):  # numpy scalars
        return edp_literal(value.item())
    raise TypeError(f"no FreeFEM literal for {value!r}")


INCLUDE_RE = re.compile(r'^\s*include\s+"([^"]+\.idp)"', re.MULTILINE)


def render(template: str, out: str | Path, **context) -> tuple[Path, str]:
    """Render ``templates/<template>`` to ``out`` with its idp libraries beside it.

    Parameters
    ----------
    template : str
        File name in ``templates/`` (e.g. ``quasistatic.edp.j2``).
    out : path-like
        The ``.edp`` file to write; its directory receives the included
        ``edp/*.idp`` files and a ``freefem++.pref``.
    **context
        Template variables (numbers, strings, paths).

    Returns
    -------
    path : Path
        The rendered program.
    sha256 : str
        Hash of the program text and of every library it includes.
    """
    env = environment()
    env.filters["edp"] = edp_literal
    try:
        text = env.get_template(template).render(**context)
    except jinja2.TemplateNotFound:
        names = sorted(p.name for p in TEMPLATE_DIR.glob("*.j2"))
        raise FileNotFoundError(f"template {template!r} not found; available: {names}") from None
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = [text]
    for name in included_libraries(text):
        src = EDP_DIR / name
        if src.is_file():
            lib = src.read_text()
            atomic_write_text(out.parent / name, lib)
            parts.append(lib)
    for name in project_plugins("\n".join(parts)):
        parts.append((PLUGIN_SOURCE_DIR / f"{name}.cpp").read_text())
        install_plugin(name, out.parent)
    write_pref(out.parent)
    atomic_write_text(out, text)
    return out, digest("\n".join(parts))


def included_libraries(text: str) -> list[str]:
    """Every ``edp/*.idp`` a program (or a template) includes, transitively.

    Parameters
    ----------
    text : str
        FreeFEM source; its ``include "name.idp"`` lines are followed into ``edp/``
        (FreeFEM's own libraries, such as ``getARGV.idp``, are not in ``edp/`` and are
        left out).

    Returns
    -------
    list of str
        File names in ``edp/``, each once.
    """
    seen: list[str] = []
    todo = INCLUDE_RE.findall(text)
    while todo:
        name = todo.pop()
        if name in seen or not (EDP_DIR / name).is_file():
            continue
        seen.append(name)
        todo.extend(INCLUDE_RE.findall((EDP_DIR / name).read_text()))
    return seen


LOAD_RE = re.compile(r'^\s*load\s+"([^"]+)"', re.MULTILINE)
BUILD_FLAGS_RE = re.compile(r"^//\s*cemgran-build:(.*)$", re.MULTILINE)


class PluginBuildError(RuntimeError):
    """A plugin of edp/plugin/ could not be compiled."""


def project_plugins(text: str) -> list[str]:
    """The project's plugins (``edp/plugin/<name>.cpp``) that FreeFEM source loads."""
    names = []
    for name in LOAD_RE.findall(text):
        if (PLUGIN_SOURCE_DIR / f"{name}.cpp").is_file() and name not in names:
            names.append(name)
    return names


def build_plugin(name: str) -> Path:
    """Compile ``edp/plugin/<name>.cpp`` with ``ff-c++`` unless its build is up to date.

    The compiler flags are the source's ``// cemgran-build:`` line. The build happens in
    a private directory and is moved into place, under a lock, so that programs started
    side by side never load a half-written library.

    Parameters
    ----------
    name : str
        The plugin's name (what FreeFEM's ``load`` names).

    Returns
    -------
    Path
        :func:`plugin_library`: ``<build dir>/<name>-<source hash>.so``.

    Raises
    ------
    PluginBuildError
        When ``ff-c++`` is missing (Debian's ``libfreefem++-dev``; ``make install``
        installs it) or the compilation fails; the message holds the compiler's output.
    """
    src = PLUGIN_SOURCE_DIR / f"{name}.cpp"
    lib = plugin_library(name)
    if lib.is_file():
        return lib
    compiler = shutil.which("ff-c++")
    if compiler is None:
        raise PluginBuildError(
            f"cannot build the FreeFEM plugin {name!r}: ff-c++ is not on the PATH "
            "(Debian packages libfreefem++-dev, libmumps-seq-dev and g++; `make install` "
            "installs them)")
    PLUGIN_BUILD_DIR.mkdir(parents=True, exist_ok=True)
    with open(PLUGIN_BUILD_DIR / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if lib.is_file():
            return lib
        work = PLUGIN_BUILD_DIR / f".{name}.{os.getpid()}"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir()
        shutil.copy(src, work / src.name)
        flags = " ".join(BUILD_FLAGS_RE.findall(src.read_text())).split()
        proc = subprocess.run([compiler, src.name, *flags], cwd=work, capture_output=True,
                              text=True)
        built = work / f"{name}.so"
        if proc.returncode != 0 or not built.is_file():
            output = (proc.stdout + proc.stderr).strip().splitlines()
            errors = [line for line in output if "error" in line.lower()] or output[-20:]
            raise PluginBuildError(f"ff-c++ failed on {src}:\n" + "\n".join(errors[-20:]))
        os.replace(built, lib)
        shutil.rmtree(work, ignore_errors=True)
    return lib


def plugin_library(name: str) -> Path:
    """The build of plugin ``name`` for its present source:
    ``<build dir>/<name>-<sha256 of the source, 16 digits>.so``."""
    src = PLUGIN_SOURCE_DIR / f"{name}.cpp"
    return PLUGIN_BUILD_DIR / f"{name}-{digest(src.read_bytes())[:16]}.so"


def build_all_plugins() -> list[Path]:
    """Build every plugin of ``edp/plugin/`` (what ``make install`` runs)."""
    return [build_plugin(src.stem) for src in sorted(PLUGIN_SOURCE_DIR.glob("*.cpp"))]


def install_plugin(name: str, directory: str | Path) -> Path:
    """Put the up-to-date build of plugin ``name`` in ``directory`` (FreeFEM loads ``./``)."""
    lib = build_plugin(name)
    dest = Path(directory) / f"{name}.so"
    if not dest.is_file() or not filecmp.cmp(lib, dest, shallow=False):
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}")
        shutil.copy2(lib, tmp)
        os.replace(tmp, dest)
    return dest


def install_program_plugins(program: Path) -> None:
    """Install the project plugins that a program or the libraries beside it load."""
    texts = [program.read_text()]
    texts += [(program.parent / n).read_text() for n in included_libraries(texts[0])
              if (program.parent / n).is_file()]
    for name in project_plugins("\n".join(texts)):
        install_plugin(name, program.parent)


PROGRESS_RE = re.compile(r"^PROGRESS\s+(.*)$")
LINE_RES = (re.compile(r"Error line number (\d+), in file ([^,]+),"),
            re.compile(r"current line = (\d+)"),
            re.compile(r"line number :(\d+)"))


def parse_progress(line: str) -> dict[str, str] | None:
    """``PROGRESS step=3 strain=1e-3`` → ``{"step": "3", "strain": "1e-3"}``."""
    m = PROGRESS_RE.match(line.strip())
    if not m:
        return None
    out = {}
    for token in m.group(1).split():
        key, sep, value = token.partition("=")
        if sep:
            out[key] = value
    return out


def parse_error(output: str) -> tuple[int | None, str]:
    """FreeFEM's failing line and message from its output."""
    line = None
    for rx in LINE_RES:
        m = rx.search(output)
        if m:
            line = int(m.group(1))
            break
    msg = ""
    for rx in (r"(Compile error : .*)", r"(Exec error : .*)", r"(Assertion fail .*)",
               r"(Load error : .*)",
               r"(Error: .*)", r"(Error .*)"):
        m = re.search(rx, output)
        if m:
            msg = m.group(1).strip()
            break
    extra = re.search(r"Out of bound[^\n]*", output)
    if extra:
        msg = f"{msg} ({extra.group(0).strip()})" if msg else extra.group(0).strip()
    return line, msg or "no message (see the output)"


def _libc_prctl():
    """libc's prctl, loaded once here (not between fork and exec), or None."""
    import ctypes
    import ctypes.util

    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _libc_prctl()
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when the parent (this Python process) dies.

    FreeFEM runs in its own session (a Ctrl-C reaches Python only) and would otherwise
    outlive a Python process that ends without reaching its clean-up: seen with a SIGTERM
    to a paper-scale ``cemgran run``, and always so with kill -9.
    """
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, signal.SIGKILL)


def run(program: str | Path, args: Iterable[str] = (), timeout: float | None = None,
        progress: Callable[[dict[str, str]], None] | None = None,
        log: str | Path | None = None, echo: Callable[[str], None] | None = None,
        env: dict | None = None, silence_timeout: float | None = None,
        stats: dict | None = None, memory_limit_mib: float | None = None) -> str:
    """Run a FreeFEM program in its own directory.

    Parameters
    ----------
    program : path-like
        The ``.edp`` file.
    args : iterable of str
        Extra arguments after the program (read with ``getARGV``).
    timeout : float, optional
        Seconds before the program is killed (a :class:`FreeFemError` with code 124).
    progress : callable, optional
        Called with the parsed fields of every ``PROGRESS`` line.
    log : path-like, optional
        Where the whole output is appended.
    echo : callable, optional
        Called with every non-progress output line (e.g. ``print``).
    env : dict, optional
        Extra environment variables. Unless they say otherwise, FreeFEM runs with
        ``OMP_NUM_THREADS=1`` and glibc's allocator set by :data:`MALLOC_ENV`
        (``CEMGRAN_MALLOC=system``: glibc's defaults).
    silence_timeout : float, optional
        Seconds the program may go without printing a line before it is taken for hung
        and killed (a :class:`FreeFemError` with code 124 that says so).
    stats : dict, optional
        Filled, also when the program fails, with ``longest_silence_s``: the longest time
        the program printed nothing (from its start to its first line, between two lines
        or from its last line to its end), s; with a memory limit, also
        ``peak_resident_mib``, the largest resident memory seen, MiB.
    memory_limit_mib : float, optional
        Resident memory the program may hold, MiB, looked at every :data:`MEMORY_POLL_S`.
        Past it the program is killed (a :class:`FreeFemError` with code
        :data:`EXIT_MEMORY_LIMIT` that says how much it held).

    Returns
    -------
    str
        The whole output.
    """
    exe = find_freefem()
    program = Path(program).resolve()
    write_pref(program.parent)
    install_program_plugins(program)
    cmd = [exe, "-nw", "-ne", "-v", "0", program.name, *args]
    full_env = dict(os.environ, **(env or {}))
    # One thread per process: probes run side by side at the Python level instead.
    full_env.setdefault("OMP_NUM_THREADS", "1")
    if full_env.get("CEMGRAN_MALLOC") != "system":
        # the project's allocator settings win over inherited ones (a Dask nanny sets its
        # own MALLOC_TRIM_THRESHOLD_ for its workers); only ``env`` or
        # CEMGRAN_MALLOC=system changes them
        for key, value in MALLOC_ENV.items():
            full_env[key] = (env or {}).get(key, value)
    proc = subprocess.Popen(cmd, cwd=program.parent, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1, env=full_env,
                            start_new_session=True, preexec_fn=_die_with_parent)
    lines: list[str] = []
    tail: deque[str] = deque(maxlen=40)
    logf = open(log, "a", buffering=1) if log else None  # line-buffered: tail -f works
    timed_out = threading.Event()
    silent = threading.Event()
    ended = threading.Event()
    last_line = [time.monotonic()]
    longest = [0.0]

    def _kill(flag: threading.Event = timed_out):
        flag.set()
        with contextlib.suppress(OSError):
            os.killpg(proc.pid, signal.SIGKILL)

    def _watch_silence():
        while not ended.wait(min(5.0, silence_timeout / 4)):
            if time.monotonic() - last_line[0] > silence_timeout:
                _kill(silent)
                return

    over_memory = threading.Event()
    peak_kib = [0]

    def _watch_memory():
        from .resources import process_rss_kib

        while not ended.wait(MEMORY_POLL_S):
            peak_kib[0] = max(peak_kib[0], process_rss_kib(proc.pid))
            if peak_kib[0] > 1024 * memory_limit_mib:
                _kill(over_memory)
                return

    timer = threading.Timer(timeout, _kill) if timeout else None
    if timer:
        timer.daemon = True
        timer.start()
    if silence_timeout:
        threading.Thread(target=_watch_silence, daemon=True).start()
    if memory_limit_mib:
        threading.Thread(target=_watch_memory, daemon=True).start()
    t0 = time.monotonic()
    try:
        assert proc.stdout is not None
        for raw in proc.stdout:
            now = time.monotonic()
            longest[0] = max(longest[0], now - last_line[0])
            last_line[0] = now
            line = raw.rstrip("\n")
            lines.append(line)
            tail.append(line)
            if logf:
                logf.write(raw)
            fields = parse_progress(line)
            if fields is not None:
                if progress:
                    fields.setdefault("elapsed_s", f"{time.monotonic() - t0:.1f}")
                    progress(fields)
            elif echo and line.strip():
                echo(line)
        rc = proc.wait()
    except BaseException:
        with contextlib.suppress(OSError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise
    finally:
        ended.set()
        if stats is not None:
            stats["longest_silence_s"] = round(max(longest[0],
                                                   time.monotonic() - last_line[0]), 2)
            if memory_limit_mib:
                stats["peak_resident_mib"] = round(peak_kib[0] / 1024, 1)
        if timer:
            timer.cancel()
        if logf:
            logf.close()
    output = "\n".join(lines)
    if silent.is_set():
        raise FreeFemError(program, 124, None, f"printed nothing for {silence_timeout:.0f} s "
                           "and was taken for hung", "\n".join(tail))
    if over_memory.is_set():
        raise FreeFemError(program, EXIT_MEMORY_LIMIT, None,
                           f"held {peak_kib[0] / 2**20:.2f} GiB resident, more than its "
                           f"limit of {memory_limit_mib / 1024:.2f} GiB", "\n".join(tail))
    if timed_out.is_set():
        raise FreeFemError(program, 124, None, f"timed out after {timeout:.0f} s",
                           "\n".join(tail))
    if rc != 0:
        line, msg = parse_error(output)
        raise FreeFemError(program, rc, line, msg, "\n".join(tail))
    return output

