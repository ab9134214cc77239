"""vocabtree: visual place recognition and image retrieval with a vocabulary tree."""

from . import runtime
from .config import (
    AddConfig,
    FeatureConfig,
    IndexConfig,
    LoopConfig,
    QueryConfig,
    TreeConfig,
    VerifyConfig,
)
from .database import AddReport, Database, Hit, Index
from .errors import (
    Busy,
    Error,
    FormatError,
    ImageError,
    NotAnImage,
    NotFound,
    ParameterError,
    ReadOnly,
    TooLarge,
)
from .features import Features, Upload, extract, extract_many, list_images
from .layouts import open_database
from .loops import Loop, LoopDetector, SequenceMatcher
from .sharding import ShardedDatabase
from .verify import Verification
from .vocab import Vocabulary

__version__ = "0.1.0"

__all__ = [
    "AddConfig", "FeatureConfig", "IndexConfig", "LoopConfig", "QueryConfig", "TreeConfig", "VerifyConfig",
    "Error", "FormatError", "ImageError", "NotAnImage", "TooLarge", "ParameterError", "NotFound", "Busy",
    "ReadOnly", "Features", "Upload", "extract", "extract_many", "list_images",
    "Vocabulary", "Database", "ShardedDatabase", "Index", "open_database", "Hit", "AddReport", "Verification",
    "LoopDetector", "Loop", "SequenceMatcher", "runtime",
]
