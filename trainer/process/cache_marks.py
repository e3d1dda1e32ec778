"""What the processing runner's episode cache (`<out>/work/<config fingerprint>/<episode_id>.json`)
records instead of a file's sha256 when it could not process the file, so that the next run tries
again. Read by the runner and by the ingest dashboard; imports nothing."""

WORK = "work"  # the cache folder under a processing output
DAMAGED = "damaged"  # the stored file's bytes no longer match its manifest
CRASHED = "crashed"  # processing raised; the reason is in the record
NOT_FRESH = (DAMAGED, CRASHED)
