"""PySide6 widgets and the collector's main window (issue 3). Reads recorder status snapshots and
sends recorder commands; does no device or disk I/O itself."""
