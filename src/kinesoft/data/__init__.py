"""Simulated datasets: the zarr store (format "kinesoft-sim" v1) and their generation.

    from kinesoft.data import open_sim_dataset, load_samples, run_simulate, SimulateConfig

Layout and units: docs/CONTRACTS.md and kinesoft.data.store.
"""

from kinesoft.data.generate import SimulateConfig, SimulateReport, run_simulate
from kinesoft.data.store import (
    FORMAT,
    FORMAT_VERSION,
    UNITS,
    DatasetError,
    SimDataset,
    SimSamples,
    create_sim_dataset,
    dict_hash,
    load_samples,
    open_sim_dataset,
    write_trajectory,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "UNITS",
    "DatasetError",
    "SimDataset",
    "SimSamples",
    "SimulateConfig",
    "SimulateReport",
    "create_sim_dataset",
    "dict_hash",
    "load_samples",
    "open_sim_dataset",
    "run_simulate",
    "write_trajectory",
]
