"""Pipeline stages: one function per stage that reads its input files, writes its output file and logs to
the run recording (plan, scan, reconstruct, register)."""
