"""vocabtree: visual place recognition and image retrieval with a vocabulary tree."""

from .database import AddReport, Database, Hit
from .errors import Error, FormatError, ImageError, ParameterError
from .features import FeatureConfig, Features, extract, extract_many
from .invfile import InvertedFile
from .loops import Loop, LoopConfig, LoopDetector
from .verify import Verification, VerifyConfig
from .vocabulary import Vocabulary

__version__ = "0.1.0"

__all__ = [
    "Error", "FormatError", "ImageError", "ParameterError",
    "FeatureConfig", "Features", "extract", "extract_many",
    "Vocabulary", "Database", "Hit", "AddReport", "InvertedFile",
    "Verification", "VerifyConfig", "LoopDetector", "LoopConfig", "Loop",
]
