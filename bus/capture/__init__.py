"""The run's traffic on disk: ``record`` (`risnoma record`: every message into an MCAP file, bytes
as they travelled), ``reading`` (a capture read back, finished or cut short), ``inspect``
(summaries, decoding, export) and ``play`` (published again, with its timing or as fast as it can).

Imports: ``bus.wire`` (to name and decode what it stores) and ``bus.net`` (a session, the keys);
never ``bus.role`` (the recorder is a byte mover, not a role with a status file).
"""
