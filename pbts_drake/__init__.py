"""pbts-drake: pose-based tactile servo control (Lepora & Lloyd) as a Drake systems diagram."""

__version__ = "0.1.0"
