"""Helpers that serve several stages: command lines (`cli`), the shared folder (`paths`), progress bars
and logging (`progress`), image conversions (`images`), benchmark sections (`report`), atomic writes
(`files`)."""
