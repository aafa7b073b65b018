"""lfd_torch: learning from demonstrations in MDPs, after Piot, Geist & Pietquin (TNNLS 2017)."""

__version__ = "0.2.0"
