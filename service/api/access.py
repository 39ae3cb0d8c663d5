"""API keys (``docs/conventions.md``, Access): the keys file, authentication and per-key scenes.

The keys file has one key per line, ``NAME:SHA256HEX`` (every scene) or
``NAME:SHA256HEX:scene1,scene2`` (those scenes; an empty list is an error, not "all");
``#`` starts a comment. At start-up a bad line is an error; on reload the valid lines take
effect and each bad one is refused with its line number (so that a revocation in the same
edit is never lost), and a keys file that went away leaves no key valid. ``SHA256HEX`` is the
lowercase hex SHA-256 of the key's UTF-8 bytes: the server never holds a key itself, and
nothing here logs a key or a hash (only key names).

Clients send ``Authorization: Bearer KEY`` or ``X-API-Key: KEY`` (gRPC: the same names in
metadata), once: several keys in one request are 401 as well, whichever transport (REST
would have read the first, gRPC the last). A missing or unknown key is 401
``unauthorized`` (gRPC UNAUTHENTICATED); a scene
outside the key's list does not exist for that key (404 ``unknown_scene``, absent from the
scene list). The presented key's hash is compared with every entry's in constant time
(:func:`hmac.compare_digest`, all entries, whichever matches), so the answer's timing says
nothing about which bytes or which entry matched.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from service.api.errors import ApiError

#: A keys file larger than this is refused (a key line is under 200 bytes).
MAX_KEYS_FILE_BYTES = 1 << 20
_LINE = re.compile(r"^(?P<name>[A-Za-z0-9_.@-]+):(?P<hash>[0-9a-f]{64})(?::(?P<scenes>.*))?$")


@dataclass(frozen=True)
class Key:
    """One entry of the keys file.

    Attributes:
        name: who the key belongs to (what logs may show).
        digest: SHA-256 of the key (32 bytes).
        scenes: the scenes it may use, or None for all.
    """

    name: str
    digest: bytes
    scenes: frozenset[str] | None


@dataclass(frozen=True)
class Principal:
    """Who is calling: a key's name and scenes, or anyone when keys are off."""

    name: str | None
    scenes: frozenset[str] | None

    def may_use(self, scene: str) -> bool:
        """Whether this caller may see the scene."""
        return self.scenes is None or scene in self.scenes

    def visible(self, names: Iterable[str]) -> list[str]:
        """The scene names this caller may see, sorted."""
        return sorted(n for n in names if self.may_use(n))

    def scene(self, requested: str | None, loaded: Iterable[str]) -> str | None:
        """The scene a request may use: its own, or the only one the caller can see.

        Raises:
            ApiError: 404 ``unknown_scene`` for a scene outside the caller's list (the
            same answer as for a scene that is not loaded).
        """
        if requested is not None:
            if not self.may_use(requested) or requested not in set(loaded):
                mine = self.visible(loaded)
                raise ApiError(404, "unknown_scene", f"no scene named {requested!r} is loaded "
                               f"(scenes: {', '.join(mine) if mine else 'none'})")
            return requested
        if self.scenes is None:
            return None  # the pipeline picks the only scene, or asks for one
        mine = self.visible(loaded)
        if not mine:
            raise ApiError(404, "unknown_scene", "no scene is loaded for this key")
        if len(mine) > 1:
            raise ApiError(422, "scene_required", "several scenes are loaded: name one with "
                           f"'scene' ({', '.join(mine)})")
        return mine[0]


ANYONE = Principal(None, None)


class Keys:
    """The loaded keys file (or none: everyone is :data:`ANYONE`)."""

    def __init__(self, keys: Iterable[Key] = (), enabled: bool = False) -> None:
        self.keys, self.enabled = tuple(keys), enabled

    @classmethod
    def load(cls, path: Path | None) -> Keys:
        """Parse a keys file; None: keys are off.

        Raises:
            ValueError: naming every line (never its content) that is not a key entry.
        """
        keys, problems = cls.parse(path)
        if problems:
            raise ValueError("; ".join(problems))
        return keys

    @classmethod
    def parse(cls, path: Path | None) -> tuple[Keys, list[str]]:
        """The valid entries of a keys file and a problem per bad line (reload's reading).

        Raises:
            OSError: the file cannot be read.
        """
        if path is None:
            return cls(), []
        if path.stat().st_size > MAX_KEYS_FILE_BYTES:
            raise OSError(f"{path}: larger than {MAX_KEYS_FILE_BYTES} bytes")
        keys, names, problems = [], set(), []
        for number, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            match = _LINE.match(line)
            where = f"{path}:{number}"
            if match is None:
                problems.append(f"{where}: not NAME:SHA256HEX[:scene,...] (hex: 64 lowercase "
                                "digits)")
                continue
            if match["name"] in names:
                problems.append(f"{where}: key name {match['name']!r} is used twice")
                continue
            scenes = match["scenes"]
            allowed = None
            if scenes is not None:
                allowed = frozenset(s.strip() for s in scenes.split(",") if s.strip())
                if not allowed:
                    problems.append(f"{where}: the scene list after the second ':' is empty "
                                    "(drop the ':' for every scene)")
                    continue
            names.add(match["name"])
            keys.append(Key(match["name"], bytes.fromhex(match["hash"]), allowed))
        return cls(keys, enabled=True), problems

    def authenticate(self, headers: Iterable[tuple[str, str]]) -> Principal:
        """The caller of a request with these header (or gRPC metadata) pairs.

        Raises:
            ApiError: 401 ``unauthorized`` when keys are on and no valid one was sent, or
            several were.
        """
        if not self.enabled:
            return ANYONE
        presented = _presented(headers)
        if presented is None:
            raise ApiError(401, "unauthorized", "send an API key: 'Authorization: Bearer KEY' "
                           "or 'X-API-Key: KEY'")
        digest = hashlib.sha256(presented.encode("utf-8")).digest()
        found = None
        for key in self.keys:  # every entry, so that timing does not tell which one matched
            if hmac.compare_digest(digest, key.digest):
                found = key
        if found is None:
            raise ApiError(401, "unauthorized", "unknown API key")
        return Principal(found.name, found.scenes)


def _presented(headers: Iterable[tuple[str, str]]) -> str | None:
    """The key of ``authorization: Bearer KEY`` or ``x-api-key: KEY``, if any.

    Raises:
        ApiError: 401 when more than one key was sent (in either header, or both).
    """
    found = []
    for name, value in headers:
        name = name.lower()
        if name == "authorization":
            scheme, _, token = value.strip().partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                found.append(token.strip())
        elif name == "x-api-key" and value.strip():
            found.append(value.strip())
    if len(found) > 1:
        raise ApiError(401, "unauthorized", "send one API key, not several")
    return found[0] if found else None


def new_key(name: str, scenes: Iterable[str] = ()) -> tuple[str, str]:
    """A fresh random key and its keys-file line ``NAME:SHA256HEX[:scenes]``.

    Raises:
        ValueError: for a name the file format cannot hold.
    """
    scenes = [s for s in scenes if s]
    key = secrets.token_urlsafe(32)
    line = f"{name}:{hashlib.sha256(key.encode('utf-8')).hexdigest()}"
    if scenes:
        line += ":" + ",".join(scenes)
    if _LINE.match(line) is None:
        raise ValueError(f"key name {name!r}: use letters, digits and _.@- only")
    return key, line
