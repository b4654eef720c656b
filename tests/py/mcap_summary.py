"""Reads an MCAP file with the Python `mcap` package (a reader mmsim did not write) and prints
JSON: per channel its message count, schema name and encodings, plus the chunk compressions.

usage: mcap_summary.py FILE            the file's summary section (a complete file)
       mcap_summary.py --stream FILE   a linear scan that stops at the first broken record
                                       (a file whose writer was killed)
"""
import json
import sys

from mcap.reader import NonSeekingReader, make_reader


def summary(path):
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
        if s is None:
            raise SystemExit(f"{path}: no summary section")
        out = {"channels": {}, "compression": sorted({c.compression for c in s.chunk_indexes})}
        for c in s.channels.values():
            schema = s.schemas.get(c.schema_id)
            out["channels"][c.topic] = {
                "count": s.statistics.channel_message_counts.get(c.id, 0),
                "schema": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "message_encoding": c.message_encoding,
            }
        return out


def stream(path):
    counts = {}
    error = None
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            # In file order: ordering by log time would buffer, and lose everything at the break.
            for _schema, channel, _message in reader.iter_messages(log_time_order=False):
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
        except Exception as e:  # the truncated tail
            error = type(e).__name__
    return {"channels": {t: {"count": n} for t, n in counts.items()}, "stopped_by": error}


if __name__ == "__main__":
    if sys.argv[1] == "--stream":
        print(json.dumps(stream(sys.argv[2])))
    else:
        print(json.dumps(summary(sys.argv[1])))
