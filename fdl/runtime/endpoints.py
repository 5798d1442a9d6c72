"""Where the teacher server listens, and how its peers know each other (zmq CURVE).

    loopback("tcp://127.0.0.1:5555") -> True;  loopback("tcp://*:5555") -> False
        # ipc:// is local: True
    public, secret = write_keys(DIR)
        # `fdl deploy keys DIR`: the server's key pair (DIR/teacher-server.key*)
    secure_server(socket, DIR)              # before bind: CURVE with the server's secret key
    secure_client(socket, endpoint, KEY)   # before connect: the client pins the server's public key

A server that binds anything but loopback (or ipc) must encrypt and authenticate: CURVE with a key
pair written by `write_keys`, the secret half kept on the server. Its clients pin the public half
(realtime.teacher_server_key), so a peer that lacks the server's secret key cannot complete the
handshake and so cannot serve chunks; the clients' own keys are ephemeral (the server answers any
client that knows its public key). A loopback server is reached only from its own machine and needs
no keys (they are used when given). zmq.auth writes the files: the public one readable, the
secret one mode 0600.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path

import zmq
import zmq.auth

KEY_NAME = "teacher-server"  # DIR/teacher-server.key (public) and DIR/teacher-server.key_secret
LOOPBACK_NAMES = ("localhost",)


def host_of(endpoint: str) -> str | None:
    """The host of a tcp:// endpoint ("*" for every interface), None for ipc:// (a local socket
    file); a ValueError for anything else."""
    if endpoint.startswith("ipc://") and len(endpoint) > len("ipc://"):
        return None
    if not endpoint.startswith("tcp://"):
        raise ValueError(f"{endpoint!r} is no zmq endpoint: tcp://HOST:PORT (or ipc://PATH)")
    address = endpoint.removeprefix("tcp://")
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{endpoint!r} needs a host and a port 1-65535: tcp://127.0.0.1:5555")
    return host.removeprefix("[").removesuffix("]")


def loopback(endpoint: str) -> bool:
    """Whether `endpoint` is reachable from this machine only: an ipc:// socket or a
    loopback address."""
    host = host_of(endpoint)
    if host is None or host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # "*", an interface name or a host name: not known to be loopback
        return False


def key_files(directory: str | Path) -> tuple[Path, Path]:
    """(public, secret) key file of a key directory."""
    directory = Path(directory)
    return directory / f"{KEY_NAME}.key", directory / f"{KEY_NAME}.key_secret"


def write_keys(directory: str | Path) -> tuple[Path, Path]:
    """Write a new server key pair into `directory` (created); refuses to replace
    an existing pair."""
    public, secret = key_files(directory)
    for path in (public, secret):
        if path.exists():
            raise FileExistsError(
                f"{path} exists: keep that pair (its clients pinned it) or remove it first"
            )
    Path(directory).mkdir(parents=True, exist_ok=True)
    zmq.auth.create_certificates(str(directory), KEY_NAME)
    os.chmod(secret, 0o600)
    return public, secret


def _load(path: Path, secret: bool) -> tuple[bytes, bytes | None]:
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} does not exist: write the server's keys with `fdl deploy keys DIR`"
        )
    try:
        public, private = zmq.auth.load_certificate(str(path))
    except (ValueError, OSError) as err:
        raise ValueError(
            f"{path} is no zmq CURVE key file ({err}): write one with `fdl deploy keys DIR`"
        ) from None
    if secret and private is None:
        raise ValueError(f"{path} holds no secret key: the server needs {KEY_NAME}.key_secret")
    return public, private


def secure_server(socket: zmq.Socket, directory: str | Path) -> None:
    """Make `socket` (not yet bound) a CURVE server with the key pair in `directory`."""
    public, secret = _load(key_files(directory)[1], secret=True)
    socket.curve_publickey, socket.curve_secretkey = public, secret
    socket.curve_server = True


def secure_client(socket: zmq.Socket, endpoint: str, server_key: str | Path | None) -> None:
    """Make `socket` (not yet connected) a CURVE client of the server whose public key file is
    `server_key`; a ValueError for a non-loopback endpoint without one."""
    if server_key is None:
        if not loopback(endpoint):
            raise ValueError(
                f"{endpoint} is not a loopback endpoint: pin the server's public key with "
                "realtime.teacher_server_key=DIR/teacher-server.key (written by `fdl deploy keys "
                "DIR` where the server runs)"
            )
        return
    server_public, _ = _load(Path(server_key), secret=False)
    socket.curve_publickey, socket.curve_secretkey = zmq.curve_keypair()
    socket.curve_serverkey = server_public
