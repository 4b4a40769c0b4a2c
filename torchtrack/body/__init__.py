"""Body model: PCA shape space, 51-joint skeleton with 31 DoF, skinning, Jacobians."""

from . import poses, skeleton
from .actor import Actor
from .model import BodyJacobian, BodyModel, BodyOutput
from .model_data import BodyModelData, load_body_model_data, model_path

__all__ = ["Actor", "poses", "BodyModel", "BodyOutput", "BodyJacobian", "BodyModelData", "load_body_model_data",
           "model_path", "skeleton"]
