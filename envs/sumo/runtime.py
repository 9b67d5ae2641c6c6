"""Finding Eclipse SUMO, building the network, and running one simulation.

Everything here needs the optional extra ``pcbf-sb3[sumo]`` (the PyPI wheels
``eclipse-sumo``, ``libsumo``, ``sumolib``, ``traci``); :func:`sumo_home`
raises :class:`SumoNotInstalledError` naming it when they are missing. No
module here imports SUMO at import time, so ``import envs`` works without it.

The network is built by ``netconvert`` from the plain XML shipped in
``envs/sumo/data`` (nodes, edges, connections) at first use, into
``$XDG_CACHE_HOME/pcbf-sb3/sumo/<digest>/`` (``~/.cache`` without
``XDG_CACHE_HOME``); the digest covers the XML, the netconvert options and the
SUMO version. The build goes to a temporary directory that is renamed into
place, so processes building at the same time do not see half a file.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import shutil
import subprocess
import tempfile
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pcbf_filter.validation import choice

__all__ = [
    "NETCONVERT_OPTIONS",
    "Simulation",
    "SumoNotInstalledError",
    "build_network",
    "close_simulations",
    "libsumo_available",
    "sumo_home",
]

Backend = Literal["libsumo", "traci"]

_EXTRA_HINT = (
    "SumoRampMerge-v0 needs Eclipse SUMO: pip install 'pcbf-sb3[sumo]' "
    "(the PyPI packages eclipse-sumo, libsumo, sumolib and traci)"
)

#: netconvert options of the build (part of the cache digest): keep the
#: coordinates of the XML, and no turnarounds at the ends.
NETCONVERT_OPTIONS = (
    "--offset.disable-normalization",
    "true",
    "--no-turnarounds",
    "true",
)

_NET_NAME = "ramp.net.xml"
_XML = ("ramp.nod.xml", "ramp.edg.xml", "ramp.con.xml")


class SumoNotInstalledError(ImportError):
    """The optional extra ``pcbf-sb3[sumo]`` is not installed."""


def sumo_home() -> Path:
    """The SUMO installation (``SUMO_HOME``), set from the ``eclipse-sumo``
    wheel when the variable is missing.

    Raises
    ------
    SumoNotInstalledError
        If the wheel is not installed and ``SUMO_HOME`` names no SUMO.
    """
    try:
        import sumo  # the eclipse-sumo wheel; it sets SUMO_HOME if missing
    except ImportError:
        env = os.environ.get("SUMO_HOME")
        if env and (Path(env) / "bin" / "sumo").exists():
            return Path(env)
        raise SumoNotInstalledError(_EXTRA_HINT) from None
    home = Path(getattr(sumo, "SUMO_HOME", os.environ.get("SUMO_HOME", "")))
    os.environ.setdefault("SUMO_HOME", str(home))
    return home


def _binary(name: str) -> str:
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise SumoNotInstalledError(f"{_EXTRA_HINT}; {path} does not exist")
    return str(path)


def _sumo_version() -> str:
    try:
        from importlib.metadata import version

        return version("eclipse-sumo")
    except Exception:  # a SUMO_HOME install without the wheel
        return "unknown"


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pcbf-sb3" / "sumo"


def build_network(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """The SUMO network file, built by ``netconvert`` on first use.

    Parameters
    ----------
    cache_dir : path, optional
        Parent of the per-digest build directories; default
        ``$XDG_CACHE_HOME/pcbf-sb3/sumo``.

    Returns
    -------
    Path
        ``<cache_dir>/<digest>/ramp.net.xml``.

    Raises
    ------
    SumoNotInstalledError
        Without the ``sumo`` extra.
    RuntimeError
        If netconvert fails (its output is in the message).
    """
    netconvert = _binary("netconvert")
    data = resources.files("envs.sumo").joinpath("data")
    texts = {name: data.joinpath(name).read_text() for name in _XML}
    h = hashlib.sha256()
    for name in _XML:
        h.update(name.encode() + b"\0" + texts[name].encode() + b"\0")
    h.update(" ".join(NETCONVERT_OPTIONS).encode() + _sumo_version().encode())
    root = Path(cache_dir) if cache_dir is not None else _cache_root()
    final = root / h.hexdigest()[:16]
    if (final / _NET_NAME).exists():
        return final / _NET_NAME
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=root))
    try:
        for name, text in texts.items():
            (tmp / name).write_text(text)
        cmd = [
            netconvert,
            "--node-files", str(tmp / _XML[0]),
            "--edge-files", str(tmp / _XML[1]),
            "--connection-files", str(tmp / _XML[2]),
            "--output-file", str(tmp / _NET_NAME),
            *NETCONVERT_OPTIONS,
        ]  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0 or not (tmp / _NET_NAME).exists():
            raise RuntimeError(
                f"netconvert failed ({proc.returncode}): {proc.stderr or proc.stdout}"
            )
        try:
            os.rename(tmp, final)  # atomic; fails if another process won
        except OSError:
            if not (final / _NET_NAME).exists():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final / _NET_NAME


def _import_libsumo() -> Any:
    # libsumo prints a pyarrow version notice on import; nothing prints unless
    # asked, and SUMO never writes parquet here.
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo
    return libsumo


def libsumo_available() -> bool:
    """Whether the in-process ``libsumo`` backend can be imported."""
    try:
        sumo_home()
        _import_libsumo()
    except ImportError:
        return False
    return True


def _start_traci(cmd: list[str], timeout: float = 30.0) -> Any:
    """A ``sumo`` subprocess and a TraCI connection to it (not in traci's
    global pool, so it never disturbs a user's ``traci`` calls).

    ``traci.start`` would print while it waits for the server and sleep a whole
    second between tries; this polls quietly every 10 ms.
    """
    import time

    from sumolib.miscutils import getFreeSocketPort
    from traci.connection import Connection

    for _ in range(3):  # another process may take the free port first
        port = getFreeSocketPort()
        # stderr to a file, not a pipe: a pipe nobody reads can fill and block.
        err_file = tempfile.TemporaryFile()
        proc = subprocess.Popen(
            [*cmd, "--remote-port", str(port)],
            stdout=subprocess.DEVNULL,
            stderr=err_file,
        )
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                conn = Connection("localhost", port, proc, None, False, None)
            except OSError:
                time.sleep(0.01)
                continue
            err_file.close()  # SUMO keeps its own descriptor
            return conn
        if proc.poll() is None:
            proc.kill()
            err_file.close()
            raise RuntimeError(f"SUMO did not accept a TraCI connection in {timeout} s")
        err_file.seek(0)
        err = err_file.read().decode(errors="replace")
        err_file.close()
        if "port" not in err.lower():
            raise RuntimeError(f"SUMO exited ({proc.returncode}): {err.strip()}")
    raise RuntimeError("SUMO could not bind a free TraCI port")


# libsumo holds one simulation per process: the id of the Simulation using it.
_libsumo_owner: list[int | None] = [None]


class Simulation:
    """One running SUMO instance behind a uniform API.

    ``libsumo`` runs SUMO inside this process (fast; one instance per
    process); ``traci`` runs a ``sumo`` subprocess per instance and talks to
    it over a socket under a unique label, so any number can coexist.
    ``backend="auto"`` takes libsumo when it is installed and free in this
    process, else TraCI.

    Attributes
    ----------
    api : module or traci.Connection
        The domains (``api.vehicle``, ``api.simulation``, ``api.lane``...).
    backend : {"libsumo", "traci"}
    """

    def __init__(self, args: list[str], backend: str = "auto") -> None:
        choice("backend", backend, ("auto", "libsumo", "traci"))
        binary = _binary("sumo")
        if backend == "auto":
            free = _libsumo_owner[0] is None
            backend = "libsumo" if free and libsumo_available() else "traci"
        if backend == "libsumo":
            if _libsumo_owner[0] is not None:
                raise RuntimeError(
                    "backend: libsumo already runs a simulation in this process "
                    "(one per process); use backend='traci' or 'auto'"
                )
            api = _import_libsumo()
            api.start([binary, *args])
            _libsumo_owner[0] = id(self)
        else:
            api = _start_traci([binary, *args])
        self.api: Any = api
        self.backend: Backend = backend  # type: ignore[assignment]
        self._open = True

    def load(self, args: list[str]) -> None:
        """Restart the simulation with new options (same process/connection)."""
        self.api.load(args)

    def close(self) -> None:
        """End the SUMO instance (idempotent)."""
        if not self._open:
            return
        self._open = False
        try:
            self.api.close()
        finally:
            if self.backend == "libsumo" and _libsumo_owner[0] == id(self):
                _libsumo_owner[0] = None

    @property
    def is_open(self) -> bool:
        return self._open


def close_simulations(sims: list[Simulation | None], workdir: str) -> None:
    """Close ``sims`` (errors of a SUMO process that is already gone are
    ignored) and remove ``workdir``: an env's finalizer."""
    for sim in sims:
        if sim is not None:
            try:
                sim.close()
            except Exception:  # the SUMO process may already be gone
                pass
    if workdir:
        shutil.rmtree(workdir, ignore_errors=True)
