"""kinesoft: a soft robot hand that feels its own shape and learns from people who guide it.

SI units everywhere inside (m, N, Pa, s, rad). See ARCHITECTURE.md for the layout.
"""

__version__ = "0.1.0"
