"""A decoder for the ``zenoh`` command line (the ``zenoh-cli`` package): ``--decoder edgerecon``.

edgerecon's payloads are msgpack envelopes (``proto.codec``), which zenoh-cli's own decoders
show as base64 (its default) or fail on (``text``, ``json``). Installed with edgerecon, this one
is registered under zenoh-cli's plugin group ``zenoh_cli.codecs.decoders`` and prints each
message as one line of JSON: ``{"schema": ..., "v": ..., "body": {...}}``, with every array
summarised as its dtype, shape and wire bytes (a fragment's voxel blocks are not printed) and
binary fields as their length. Payloads that are not edgerecon messages (the router's admin
space, liveliness tokens) are printed as text when they are printable UTF-8 (tabs and line
ends aside), else as a one-line note (an edge's 32 KB link probe of zero bytes, or terminal
control sequences someone put on the router, are not written to the operator's terminal)::

    zenoh --mode client --connect tcp/127.0.0.1:7447 get -s 'edgerecon/**/status/**' --decoder edgerecon
"""

from __future__ import annotations

import json

from proto.codec import summarise
from proto.errors import ProtoError


def decode_to_json(key: str, value: bytes) -> str:
    """zenoh-cli decoder plugin: ``(key expression, payload bytes)`` to one line of text."""
    try:
        return json.dumps(summarise(value), separators=(",", ":"), default=str)
    except ProtoError as e:
        try:
            text = value.decode("utf-8")
        except UnicodeDecodeError:
            text = None
        if text is not None and text.replace("\t", " ").replace("\r", "").replace("\n", " ").isprintable():
            return text
        return json.dumps({"not_an_edgerecon_message": str(e), "bytes": len(value)})
