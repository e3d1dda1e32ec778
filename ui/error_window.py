"""Shown instead of the main window when the recorder cannot start (bad config, already running)."""
from __future__ import annotations

from PySide6.QtWidgets import QMainWindow, QPushButton, QVBoxLayout, QWidget

from ui import style
from ui.widgets import Banners


class ProblemWindow(QMainWindow):
    def __init__(self, title: str, text: str) -> None:
        super().__init__()
        self.setWindowTitle(title)
        self.setStyleSheet(style.SHEET)
        self.resize(800, 480)
        root = QWidget()
        lay = QVBoxLayout(root)
        self.banners = Banners()
        self.banners.set_banners([(style.LOST, text)])
        lay.addWidget(self.banners)
        lay.addStretch(1)
        close = QPushButton("Close")
        close.clicked.connect(self.close)
        lay.addWidget(close)
        self.setCentralWidget(root)
