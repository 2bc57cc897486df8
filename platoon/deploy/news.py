"""Signed news: a vehicle signs its own measurements, and whoever relays them cannot bend them.

With rounds within the sample (``[network] rounds > 1``) a vehicle passes on the others'
measurements. The bus lets a vehicle publish only on its own links, but what it says there about
another vehicle would be its word alone: so every vehicle signs its own news (Ed25519 over the
run, the vehicle, the step and the position), and a receiver checks each piece of news it takes
against its vehicle's public key. A relay that changes a position, a step or the vehicle it
names is refused, and so is one that makes news up; a relay can still withhold news, which the
other in-neighbours bring (a 2-connected network has two ways from every vehicle).

``platoon secrets`` writes each vehicle's private key and every vehicle's public key into the
``platoon`` section of the vehicle's credentials file (:func:`news_keys` reads it), which Zenoh
never sees. On an open bus nothing is signed and nothing is checked.
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from platoon.core.errors import PlatoonError
from platoon.deploy.wire import NewsItem

__all__ = ["NewsKeys", "NewsKeysError", "new_news_keys", "news_keys", "signed_bytes"]

#: What a signature covers besides the run: the vehicle, the step and the position.
_SIGNED = struct.Struct("<IQd")


class NewsKeysError(PlatoonError, ValueError):
    """A credentials file whose news keys are missing or broken."""


def signed_bytes(run: str, vehicle: int, k: int, y: float) -> bytes:
    """The bytes a vehicle signs for its measurement ``y`` of step ``k`` in run ``run``."""
    return b"platoon-news/1 " + run.encode() + b" " + _SIGNED.pack(vehicle, k, y)


@dataclass(frozen=True)
class NewsKeys:
    """One vehicle's private key (None: it only checks) and every vehicle's public key."""

    run: str
    private: Ed25519PrivateKey | None
    public: dict[int, Ed25519PublicKey]

    def sign(self, vehicle: int, k: int, y: float) -> NewsItem:
        """The vehicle's own measurement as news, signed."""
        if self.private is None:
            raise NewsKeysError(f"no private key to sign vehicle {vehicle}'s news with")
        return NewsItem(vehicle, k, y, self.private.sign(signed_bytes(self.run, vehicle, k, y)))

    def verify(self, item: NewsItem) -> bool:
        """Whether ``item`` is what its vehicle signed (False for a vehicle without a key)."""
        key = self.public.get(item.vehicle)
        if key is None:
            return False
        try:
            key.verify(item.signature, signed_bytes(self.run, item.vehicle, item.k, item.y))
        except InvalidSignature:
            return False
        return True


def new_news_keys(vehicles: list[int]) -> dict[int, tuple[str, str]]:
    """A fresh key pair per vehicle: ``{vehicle: (private, public)}``, raw bytes in base64."""
    pairs = {}
    for vehicle in vehicles:
        key = Ed25519PrivateKey.generate()
        private = key.private_bytes(
            serialization.Encoding.Raw, serialization.PrivateFormat.Raw, serialization.NoEncryption()
        )
        public = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        pairs[vehicle] = (base64.b64encode(private).decode(), base64.b64encode(public).decode())
    return pairs


def news_keys(credentials: Path, run: str) -> NewsKeys:
    """The news keys of a vehicle's credentials file (its ``platoon`` section).

    Raises
    ------
    NewsKeysError
        The file has no ``platoon`` section or a key that is not one.
    """
    try:
        section = json.loads(credentials.read_text())["platoon"]
        private = section.get("news_key")
        return NewsKeys(
            run,
            None if private is None else Ed25519PrivateKey.from_private_bytes(base64.b64decode(private)),
            {
                int(vehicle): Ed25519PublicKey.from_public_bytes(base64.b64decode(public))
                for vehicle, public in section["news_keys"].items()
            },
        )
    except (OSError, KeyError, TypeError, ValueError) as error:
        raise NewsKeysError(
            f"{credentials}: no news keys ({type(error).__name__}: {error}); write the secrets anew"
            " with `platoon secrets`"
        ) from None
