"""The run's record: its MCAP schemas, the writer, the reader, the coordinator-to-recorder feed, the
``farm recorder`` role and the 3D replay scene (docs/recording.md).

>>> from record import load_run                     # doctest: +SKIP
>>> run = load_run("runs/demo.mcap")                # numpy arrays, one entry per evaluation
"""

from record.reader import RunLog, load_run, recover, scan

__all__ = ["RunLog", "load_run", "recover", "scan"]
