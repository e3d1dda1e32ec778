# The ingest server: `dexwild serve --config configs/server.yaml` (docs/UPLOAD.md).
# Every field but tokens is optional; these are the defaults unless said.
store: ../server-store          # relative to this file's folder: <repo>/server-store
host: 127.0.0.1                 # keep it local; TLS and the outside world go through a reverse proxy
port: 8750

# Devices allowed to upload: the sha256 of each token, never the token itself.
# Make one with `dexwild serve --new-token DEVICE`; revoke one by deleting its line and restarting.
tokens:
  # FOR LOCAL TESTS ONLY: the token is `dw_local-test-token-not-a-secret`, written here in the open.
  # Delete this line on any server that other machines can reach.
  - {device: local-test, sha256: "b50a2b1eeb28e606c66ff201633fe403bf93183c2085c541143b1effef57dd7f"}

# People allowed to see the dashboard (GET /, the processing report): HTTP Basic, user = name,
# password = the viewer's token; only its sha256 here. Device tokens do not open it; with no viewer
# the dashboard is off (403). Make one with `dexwild serve --new-token NAME`; its line goes here
# with `name:` in place of `device:`. Revoke one by deleting its line and restarting.
viewers:
  # FOR LOCAL TESTS ONLY: the password is `dw_local-test-viewer-not-a-secret`, written here in the open.
  # Delete this line on any server that other machines can reach.
  - {name: local-test, sha256: "0a766774e42be1f99e1db258b20ba3842bc72b7450b2dfaa9f22a8df6896bf82"}

max_upload_bytes: 68719476736   # 64 GiB: larger uploads get 413
min_free_bytes: 1073741824      # 1 GiB: creation answers 507 when the disk would keep less free
expiry_days: 7                  # incomplete uploads are removed this long after their last write
max_chunk_bytes: 0              # a PATCH body over this gets 413 (0: no limit but the upload's length)
fsync_every_bytes: 67108864     # 64 MiB: a long PATCH without checksum becomes durable this often
write_block_bytes: 1048576      # body pieces are gathered to 1 MiB per disk write
body_idle_timeout_s: 60         # a PATCH that sends no byte this long is ended (half-open connections)
lock_wait_s: 10                 # a PATCH waits this long for a hanging earlier one on the same upload
sweep_interval_s: 3600          # how often expired uploads are removed
