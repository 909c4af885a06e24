# Read by pyswarms' Reporter through $LOG_CFG (backend/retarget/pso.py): change nothing in
# the logging set-up, so that pyswarms neither adds a root handler nor opens ./report.log.
version: 1
incremental: true
