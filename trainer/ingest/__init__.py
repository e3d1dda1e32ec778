"""The ingest server: a small tus 1.0 server (docs/UPLOAD.md) that receives episodes from the
mini-PCs' uploaders, verifies each against its manifest, puts it into the raw store exactly as
`dexwild store import` does, and queues a processing job.

Modules: `config` (ServerConfig), `tokens` (device tokens, hashed), `uploads` (the upload table on
disk), `episodes` (completion, episode states, the job table), `server` (the HTTP routes),
`dashboard` (the data manager's page), `watch` (`dexwild process --watch`: the job table into
processing runs).
"""
