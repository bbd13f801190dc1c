"""The foundation every stage stands on: errors and exit codes, atomic files, port files, child-process probes."""
