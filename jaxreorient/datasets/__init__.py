"""Data from outside the simulated world: photos with known poses (a views file), BOP datasets in,
results in BOP's CSV out, and the BOP toolkit's pose errors and recalls. Robot-agnostic: reads files,
builds :class:`jaxreorient.perception.DatabaseView` s, never imports ``sim``."""

from jaxreorient.datasets.build import build_from_entries
from jaxreorient.datasets.bop import (
                                      BopImage,
                                      BopModel,
                                      bop_images,
                                      bop_results_csv,
                                      load_bop_model,
                                      read_bop_results,
)
from jaxreorient.datasets.metrics import (
                                      BOP19_MSPD_THRESHOLDS_PX,
                                      BOP19_MSSD_THRESHOLDS,
                                      average_recall,
                                      mspd,
                                      mssd,
                                      rotation_error_deg,
                                      symmetry_transforms,
                                      translation_error,
)
from jaxreorient.datasets.model import ModelFrame, model_frame
from jaxreorient.datasets.recorded import RecordedWorld, RecordedWorldCannotExecute, video_frames
from jaxreorient.datasets.views import (
                                      VIEWS_FORMAT,
                                      VIEWS_VERSION,
                                      ViewEntry,
                                      ViewSet,
                                      database_views,
                                      parse_K,
                                      read_views_file,
)

__all__ = [
                                      "BOP19_MSPD_THRESHOLDS_PX",
                                      "BOP19_MSSD_THRESHOLDS",
                                      "VIEWS_FORMAT",
                                      "VIEWS_VERSION",
                                      "BopImage",
                                      "BopModel",
                                      "ModelFrame",
                                      "ViewEntry",
                                      "ViewSet",
                                      "average_recall",
                                      "bop_images",
                                      "bop_results_csv",
                                      "database_views",
                                      "load_bop_model",
                                      "model_frame",
                                      "mspd",
                                      "mssd",
                                      "parse_K",
                                      "read_bop_results",
                                      "read_views_file",
                                      "rotation_error_deg",
                                      "symmetry_transforms",
                                      "translation_error",
]
