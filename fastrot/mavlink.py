"""MAVLink 2 packets for many messages at once, packed with NumPy from pymavlink's message definitions.

pymavlink builds one Python object per message and packs it field by field; a run's tlog holds
tens of thousands of messages, and that was most of what telemetry cost. Here a message type's
fields are whole arrays, one entry per message: they are written into a structured array laid out
as the message's payload on the wire (pymavlink's `ordered_fieldnames`, `native_format` and
`array_lengths`), and the header and checksum of every packet are computed together.

The packets are the ones pymavlink would send (tests/test_mavlink.py compares them byte for byte):
little-endian payload with MAVLink 2's trailing zero bytes cut (one byte kept), the 10-byte header
(0xFD, length, no incompatibility or compatibility flags, sequence, system, component, 24-bit message
id), and the X.25 checksum (CRC-16/MCRF4XX) over header and payload, then the message's CRC extra
(computed by binascii in C).
No signing.
"""

from __future__ import annotations

import binascii
import functools

import numpy as np

START_BYTE = 0xFD
HEADER_SIZE = 10
CHECKSUM_SIZE = 2
STAMP_SIZE = 8  # a tlog's big-endian microsecond timestamp before each packet

# struct codes of pymavlink's native_format -> NumPy types, little-endian
_NUMPY_TYPES = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4",
                "Q": "<u8", "q": "<i8", "f": "<f4", "d": "<f8"}


# The X.25 CRC is CRC-16/CCITT with every byte and the result bit-reversed: binascii's crc_hqx
# (the unreflected CRC-16/CCITT, in C) computes it on the bit-reversed bytes.
_BIT_REVERSED = bytes(int(f"{byte:08b}"[::-1], 2) for byte in range(256))
_BIT_REVERSED_TABLE = np.frombuffer(_BIT_REVERSED, dtype=np.uint8).astype(np.uint16)


def x25_crcs(data: bytes, offsets: np.ndarray) -> np.ndarray:
    """The X.25 CRC (CRC-16/MCRF4XX, MAVLink's checksum) of each `data[offsets[i]:offsets[i + 1]]`."""
    reversed_data = memoryview(data.translate(_BIT_REVERSED))
    crcs = np.array([binascii.crc_hqx(reversed_data[start:end], 0xFFFF)
                     for start, end in zip(offsets[:-1].tolist(), offsets[1:].tolist())], dtype=np.uint16)
    return (_BIT_REVERSED_TABLE[crcs & 0xFF] << 8) | _BIT_REVERSED_TABLE[crcs >> 8]


def _kept_bytes(matrix: np.ndarray, sizes: np.ndarray) -> tuple[bytes, np.ndarray]:
    """The first sizes[i] bytes of each row of `matrix`, back to back, and where each row starts (plus the end)."""
    kept = np.arange(matrix.shape[1]) < sizes[:, None]
    return matrix[kept].tobytes(), np.concatenate(([0], np.cumsum(sizes)))


@functools.lru_cache(maxsize=None)
def wire_dtype(message_class) -> np.dtype:
    """The payload of `message_class` (a pymavlink MAVLink_*_message class) as a packed structured dtype."""
    codes = bytes(message_class.native_format).decode("ascii")[1:]  # without the leading "<"
    fields = []
    for name, code, length in zip(message_class.ordered_fieldnames, codes, message_class.array_lengths):
        if code == "c":
            fields.append((name, f"S{max(length, 1)}"))
        elif length:
            fields.append((name, _NUMPY_TYPES[code], (length,)))
        else:
            fields.append((name, _NUMPY_TYPES[code]))
    return np.dtype(fields)


class Messages:
    """Unframed messages in the order they are to be sent: message id, CRC extra, payload bytes
    (zero-padded rows) with their MAVLink 2 lengths, and the simulated time of each."""

    def __init__(self, ids, crc_extras, payloads, lengths, times_s) -> None:
        self.ids = np.asarray(ids, dtype=np.int64)
        self.crc_extras = np.asarray(crc_extras, dtype=np.uint8)
        self.payloads = np.asarray(payloads, dtype=np.uint8)
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.times_s = np.asarray(times_s, dtype=float)

    def __len__(self) -> int:
        return len(self.ids)

    def select(self, which) -> "Messages":
        return Messages(self.ids[which], self.crc_extras[which], self.payloads[which], self.lengths[which],
                        self.times_s[which])


def pack(message_class, count: int, fields: dict) -> tuple[np.ndarray, np.ndarray]:
    """Payload bytes (count x payload size) and MAVLink 2 lengths of `count` messages of
    `message_class`; `fields` maps field names to a value or an array of `count` values (fields
    left out are zero). Integer fields take integer arrays: the caller rounds and clamps."""
    payload = np.zeros(count, dtype=wire_dtype(message_class))
    for name, values in fields.items():
        payload[name] = values
    data = payload.view(np.uint8).reshape(count, payload.dtype.itemsize)
    # MAVLink 2 drops trailing zero bytes, and keeps at least one
    nonzero = data != 0
    last = data.shape[1] - np.argmax(nonzero[:, ::-1], axis=1)
    lengths = np.where(nonzero.any(axis=1), last, 1)
    return data, lengths


def combine(parts: list) -> Messages:
    """One send-ordered Messages from parts (sort_keys, message_class, payloads, lengths, times_s):
    messages are sent in ascending order of their (integer) sort keys."""
    parts = [part for part in parts if len(part[0])]
    if not parts:
        return Messages([], [], np.zeros((0, 1), dtype=np.uint8), [], [])
    width = max(part[2].shape[1] for part in parts)
    payloads = np.zeros((sum(len(part[0]) for part in parts), width), dtype=np.uint8)
    row = 0
    for _, _, data, _, _ in parts:
        payloads[row : row + len(data), : data.shape[1]] = data
        row += len(data)
    keys = np.concatenate([part[0] for part in parts])
    ids = np.concatenate([np.full(len(part[0]), part[1].id) for part in parts])
    extras = np.concatenate([np.full(len(part[0]), part[1].crc_extra) for part in parts])
    lengths = np.concatenate([part[3] for part in parts])
    times = np.concatenate([part[4] for part in parts])
    order = np.argsort(keys, kind="stable")
    return Messages(ids[order], extras[order], payloads[order], lengths[order], times[order])


def frame(messages: Messages, first_sequence: int, system: int, component: int,
          stamps_us: np.ndarray | None = None) -> tuple[bytes, np.ndarray]:
    """The packets of `messages`, numbered from `first_sequence` (mod 256), back to back, and the
    offset of each packet's start (plus the end). With `stamps_us`, each packet is preceded by its
    8-byte big-endian timestamp, as in a tlog."""
    count = len(messages)
    if count == 0:
        return b"", np.zeros(1, dtype=np.int64)
    lengths = messages.lengths
    header = np.empty((count, HEADER_SIZE), dtype=np.uint8)
    header[:, 0] = START_BYTE
    header[:, 1] = lengths
    header[:, 2:4] = 0
    header[:, 4] = (first_sequence + np.arange(count)) % 256
    header[:, 5] = system
    header[:, 6] = component
    header[:, 7] = messages.ids & 0xFF
    header[:, 8] = (messages.ids >> 8) & 0xFF
    header[:, 9] = (messages.ids >> 16) & 0xFF

    # the checksum covers the header after the start byte, the payload, and the CRC extra
    payloads = messages.payloads
    checked = np.zeros((count, HEADER_SIZE + payloads.shape[1]), dtype=np.uint8)
    checked[:, : HEADER_SIZE - 1] = header[:, 1:]
    checked[:, HEADER_SIZE - 1 : HEADER_SIZE - 1 + payloads.shape[1]] = payloads
    checked[np.arange(count), HEADER_SIZE - 1 + lengths] = messages.crc_extras
    crc = x25_crcs(*_kept_bytes(checked, HEADER_SIZE + lengths))

    prefix = STAMP_SIZE if stamps_us is not None else 0
    width = prefix + HEADER_SIZE + payloads.shape[1] + CHECKSUM_SIZE
    records = np.zeros((count, width), dtype=np.uint8)
    if stamps_us is not None:
        records[:, :STAMP_SIZE] = np.asarray(stamps_us, dtype=">u8").reshape(count, 1).view(np.uint8)
    records[:, prefix : prefix + HEADER_SIZE] = header
    body = prefix + HEADER_SIZE
    records[:, body : body + payloads.shape[1]] = payloads
    rows = np.arange(count)
    records[rows, body + lengths] = crc & 0xFF
    records[rows, body + lengths + 1] = crc >> 8
    return _kept_bytes(records, body + lengths + CHECKSUM_SIZE)
