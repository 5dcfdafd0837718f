"""MAVLink frames out of UDP datagrams, header first: the node's pre-filter.

A node hears about 30 datagrams a second from its autopilot, and a third of them are streams it
does not use (SYS_STATUS, VFR_HUD, LOCAL_POSITION_NED, GPS_RAW_INT ...), besides whatever other
systems share a mesh. pymavlink decodes each in full (CRC, signature, unpacking, a message object)
before the node can say it does not want it. Here a datagram is first split into frames by their
headers alone (MAVLink 2: ``0xFD``, length, incompat flags, compat flags, seq, sysid, compid,
3-byte msgid; MAVLink 1: ``0xFE``, length, seq, sysid, compid, msgid), and only the frames the
node would act on (``wants(sysid, compid, msgid)``, :func:`mpf_outer.node.wanted`) are
decoded, by pymavlink's own ``decode`` with its CRC and signing checks. The others are counted
(``filtered``) and dropped undecoded: dropping is what the node would have done with them.

What stays as strict as before:

* a datagram that is not a whole number of well-formed frames (garbage, a truncated frame, bytes
  between frames) goes to pymavlink's robust parser, which finds what is good in it and counts
  the rest (:func:`split` returns None for it); a datagram is a unit, so a truncated frame never
  swallows the next datagram;
* a frame the node wants is decoded with its CRC and, with a key, its signature checked; one that
  fails is bad data, counted, never handed on;
* with a key, an unsigned frame is bad data whatever its type (as pymavlink's decode says of it),
  without being decoded; a signed frame the node does not want is dropped undecoded (its
  signature unchecked: nothing of it is used);
* MAVLink 2 incompat flags other than "signed" make a frame bad, as pymavlink's parser does.
"""

from __future__ import annotations

V1, V2 = 0xFE, 0xFD
V1_OVERHEAD = 8                 # header 6 + CRC 2
V2_OVERHEAD = 12                # header 10 + CRC 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01


def split(data) -> list | None:
    """A datagram's frames as ``(start, end, sysid, compid, msgid, signed, ok_flags)`` from their headers
    alone; None when the datagram is not a whole number of frames (for the robust parser)."""
    out = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == V2:
            if i + 10 > n:
                return None
            flags = data[i + 2]
            signed = flags & IFLAG_SIGNED
            end = i + V2_OVERHEAD + data[i + 1] + (SIGNATURE_LEN if signed else 0)
            if end > n:
                return None
            out.append((i, end, data[i + 5], data[i + 6], data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16,
                        bool(signed), not flags & ~IFLAG_SIGNED))
        elif magic == V1:
            if i + 6 > n:
                return None
            end = i + V1_OVERHEAD + data[i + 1]
            if end > n:
                return None
            out.append((i, end, data[i + 3], data[i + 4], data[i + 5], False, True))
        else:
            return None
        i = end
    return out


__all__ = ["split", "V1", "V2"]
