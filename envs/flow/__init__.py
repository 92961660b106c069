"""The flow: our lattice-Boltzmann cylinder-wake solver (`envs.flow.cfd`), the stored periodic snapshots
(`envs.flow.data`) and their sampling in space and time (`envs.flow.field`)."""

from .field import FlowField, FlowFieldError, default_dataset_path

__all__ = ["FlowField", "FlowFieldError", "default_dataset_path"]
