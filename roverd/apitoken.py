"""The API token: from the config or the environment, else one kept in the state directory across restarts.

A phone that saved the page's link (`#token=...`) must still get in after the daemon restarts, so a token
made here is written once, mode 0600, and read back at every start; `roverd token --rotate` replaces it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import sys
from pathlib import Path
from typing import IO

from roverd.config import Config

log = logging.getLogger(__name__)

FILE_NAME = "token"


def state_directory(env: dict[str, str] | None = None) -> Path:
    """Where a daemon keeps its state: systemd's StateDirectory=, else $XDG_STATE_HOME/roverd (~/.local/state)."""
    env = dict(os.environ) if env is None else env
    # systemd sets STATE_DIRECTORY (a colon-separated list) for the unit's StateDirectory=roverd.
    if state := env.get("STATE_DIRECTORY"):
        return Path(state.split(":")[0])
    base = env.get("XDG_STATE_HOME") or str(Path(env.get("HOME") or Path.home()) / ".local" / "state")
    return Path(base) / "roverd"


def token_path(config: Config, env: dict[str, str] | None = None) -> Path:
    """The file that holds the generated token: api.token_file, else `token` in the state directory."""
    if config.api.token_file:
        return Path(config.api.token_file).expanduser()
    return state_directory(env) / FILE_NAME


def _write_new(path: Path, token: str, exclusive: bool) -> None:
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    if exclusive:
        # O_EXCL: of two daemons starting at once, one writes and the other reads what it wrote.
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fp:
            fp.write(token + "\n")
        return
    # Rotation replaces the file in one step, so a reader never sees it half written.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with os.fdopen(fd, "w") as fp:
            fp.write(token + "\n")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _read(path: Path) -> str | None:
    try:
        text = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise OSError(f"{path}: cannot read the token: {exc}") from exc
    if path.stat().st_mode & 0o077:
        # Anyone who can read it can drive the rover.
        os.chmod(path, 0o600)
    return text or None


def load_or_create(path: Path) -> str:
    """The token in path, made (mode 0600) if the file is missing or empty."""
    if token := _read(path):
        return token
    token = secrets.token_urlsafe(18)
    try:
        if path.exists():
            _write_new(path, token, exclusive=False)
        else:
            _write_new(path, token, exclusive=True)
    except FileExistsError:
        if existing := _read(path):
            return existing
        raise
    return token


def rotate(path: Path) -> str:
    """Replace the token in path with a new one and return it."""
    token = secrets.token_urlsafe(18)
    _write_new(path, token, exclusive=False)
    return token


def resolve(config: Config, env: dict[str, str] | None = None) -> str:
    """The daemon's token: api.token / ROVERD_TOKEN, else the persisted one (a fresh one if it cannot be kept)."""
    if config.api.token:
        return config.api.token
    path = token_path(config, env)
    try:
        return load_or_create(path)
    except OSError as exc:
        # A read-only home must not keep the rover from starting; the page link then changes at each start.
        log.warning("event=token_not_persisted path=%s error=%s", path, exc)
        return secrets.token_urlsafe(18)


ENV_FILE = "roverd.env"


def env_file_token(config_path: str | Path) -> str | None:
    """ROVERD_TOKEN from roverd.env beside a config file (the installed unit's EnvironmentFile), if set there."""
    try:
        text = Path(config_path).with_name(ENV_FILE).read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    for line in text.splitlines():
        if line.startswith("ROVERD_TOKEN="):
            return line.split("=", 1)[1].strip() or None
    return None


def cmd_token(config: Config, rotate_it: bool, out: IO[str] | None = None, config_path: str | None = None) -> int:
    """roverd token [--rotate]: print the daemon's API token (or replace the persisted one) to out (stdout)."""
    out = sys.stdout if out is None else out
    if config.api.token:
        if rotate_it:
            print("roverd token: the token is set by api.token or ROVERD_TOKEN; change it there", file=sys.stderr)
            return 2
        print(config.api.token, file=out)
        return 0
    if config_path is not None:
        # The service reads its ROVERD_TOKEN from /etc/roverd/roverd.env, beside /etc/roverd/roverd.toml.
        env_file = Path(config_path).with_name(ENV_FILE)
        try:
            service_token = env_file_token(config_path)
        except OSError as exc:
            print(f"roverd token: {env_file}: {exc.strerror or exc} (sudo roverd token --config {config_path})",
                  file=sys.stderr)
            return 1
        if service_token is not None:
            if rotate_it:
                print(f"roverd token: the token is set in {env_file}; edit it there and restart the service",
                      file=sys.stderr)
                return 2
            print(service_token, file=out)
            return 0
    path = token_path(config)
    try:
        token = rotate(path) if rotate_it else load_or_create(path)
    except OSError as exc:
        print(f"roverd token: {path}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(token, file=out)
    if rotate_it:
        print(f"roverd token: new token in {path}; a running daemon uses it after a restart", file=sys.stderr)
    return 0
