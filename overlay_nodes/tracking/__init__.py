"""Key-point tracking of the registration cue, and what a restarted tracker resumes from."""
