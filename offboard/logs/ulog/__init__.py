"""PX4 ULog in and out (docs/ulog.md): a flight's recording as a ULog, a PX4 log as a recording, a log's path.

    writer.py      the ULog file format (PX4's spec, version 1), written from numpy structured arrays
    topics.py      the uORB topics a flight's ULog holds: PX4's names, fields and frames
    export.py      a flight's merged .rrd -> ULog (`--ulog`, `offboard export-ulog`)
    importer.py    a PX4 ULog -> .rrd with the project's entity paths and layout (`offboard import-ulog`)
    reading.py     pyulog with one-line errors (not a ULog, truncated, a topic missing)
    rrd_tables.py  a .rrd read back as per-entity tables
"""
