"""Device-side durable upload queue and resumable client (to come)."""
