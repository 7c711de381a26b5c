"""AR overlay for navigated prostatectomy."""
