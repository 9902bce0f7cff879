"""The model stage: the in-memory model, its YAML file and its discretisation."""
from .discretise import discretise, van_loan
from .model_file import ModelFileError, dump_model, load_model, model_from_dict, model_to_dict, save_model
from .statespace import FORMAT, NoiseModel, Parameter, Signal, StateSpaceModel

__all__ = [
    "FORMAT", "ModelFileError", "NoiseModel", "Parameter", "Signal", "StateSpaceModel",
    "discretise", "dump_model", "load_model", "model_from_dict", "model_to_dict", "save_model", "van_loan",
]
