"""THE episode-file contract: topics, schemas (codec), metadata records, manifest, writer, reader.

Documented in docs/FORMAT.md. The server side reads episodes only through this package.
"""
