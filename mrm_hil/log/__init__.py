"""Session logs: MCAP files with protobuf records, written off the control path.

    from mrm_hil.log import LogWriter, open_log, session_record_types

    types = session_record_types(n_joints=2, cycle_extra_fields=controller.log_fields, truth=True)
    with LogWriter("logs/run.mcap", types, metadata={...}, attachments={"calibration.json": b"..."}) as log:
        log.write("/cycle", t_ns, (k, t_ns, ...))   # control thread: ~0.5 us, never blocks
    log = open_log("logs/run.mcap")                 # finished or not
    log.columns("/cycle")["q_rad"]                  # (n, 2) float64

Topics and record types: mrm_hil.log.topics; declarative records and protobuf classes:
mrm_hil.log.schema; writers: mrm_hil.log.writer; reading: mrm_hil.log.reader.
"""

from mrm_hil.log.reader import LogFile, open_log
from mrm_hil.log.schema import Field, RecordType, file_descriptor_set, message_class
from mrm_hil.log.topics import (
    CAN_FRAME,
    EVENT,
    TOPIC_CAN,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
    TOPIC_TRUTH,
    cycle_base_fields,
    cycle_record_type,
    session_record_types,
    truth_record_type,
)
from mrm_hil.log.writer import END_METADATA, SESSION_METADATA, InlineLogWriter, LogSummary, LogWriter

__all__ = [
    "Field",
    "RecordType",
    "message_class",
    "file_descriptor_set",
    "CAN_FRAME",
    "EVENT",
    "TOPIC_CAN",
    "TOPIC_CYCLE",
    "TOPIC_EVENTS",
    "TOPIC_TRUTH",
    "cycle_base_fields",
    "cycle_record_type",
    "truth_record_type",
    "session_record_types",
    "LogWriter",
    "InlineLogWriter",
    "LogSummary",
    "SESSION_METADATA",
    "END_METADATA",
    "LogFile",
    "open_log",
]
