"""How bus messages are stored in MCAP: the contract between the recorder and the datasets.

- One channel per key; the channel topic is the full key (`htd/<robot>/<suffix>`).
- Message encoding `htd-wire/1`: the message bytes exactly as they travelled on the bus
  (docs/wire-format.md), so recording adds no conversion and loses nothing.
- Each channel's schema: name = the message type name (e.g. `JointState`), encoding
  `htd-wire-schema/1`, data = the JSON of `schema_json(cls)`: the schema string, its hash,
  and every field's name, numpy dtype string and shape (ints or dimension symbols), plus
  the layout rules (header size, alignment) — enough to decode with numpy alone.
- log_time = receive wall time [ns]; publish_time = the message's sim stamp [ns];
  sequence = the message's sequence number (truncated to uint32).
"""

from __future__ import annotations

import json
from typing import Any, Final

from .wire import ALIGN, HEADER_SIZE, MAGIC, VERSION, Message

MESSAGE_ENCODING: Final = "htd-wire/1"
SCHEMA_ENCODING: Final = "htd-wire-schema/1"


def schema_json(cls: type[Message]) -> dict[str, Any]:
    """A self-contained description of one message type's layout."""
    return {
        "name": cls.__name__,
        "schema": cls.SCHEMA,
        "schema_hash": f"{cls.SCHEMA_HASH:016x}",
        "header": {
            "size": HEADER_SIZE,
            "magic": MAGIC.decode(),
            "version": VERSION,
            "struct": "<4sHHQQqqII",
            "fields": [
                "magic",
                "version",
                "flags",
                "schema_hash",
                "seq",
                "sim_ns",
                "wall_ns",
                "size",
                "ndims",
            ],
        },
        "align": ALIGN,
        "symbols": list(cls.SYMBOLS),
        "fields": [
            {"name": f.name, "dtype": f.dtype.str, "shape": list(f.shape), "doc": f.doc}
            for f in cls.FIELDS
        ],
        "docs": "docs/wire-format.md",
    }


def schema_bytes(cls: type[Message]) -> bytes:
    return json.dumps(schema_json(cls), sort_keys=True).encode()
