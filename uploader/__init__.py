"""Device-side durable upload queue and resumable, verified tus client (docs/UPLOAD.md)."""
