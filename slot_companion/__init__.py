"""slot-companion: SLOT-MPC (Hua et al., RA-L 2025) as a MAVLink offboard companion."""

__version__ = "0.1.0"
