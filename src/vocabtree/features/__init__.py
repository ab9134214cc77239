"""Images in, local features out: decoding, one extractor per descriptor kind, batches, sources."""

from .batch import Extracted, extract_many, extract_one
from .decode import Upload, decode, image_list, read_bytes, to_gray8
from .extractors import EXTRACTORS, Extractor, Features, extract, extract_gray, extractor, work_scale
from .sources import Frame, frames, frames_for, list_images

__all__ = [
    "EXTRACTORS", "Extracted", "Frame", "Upload", "Extractor", "Features", "decode", "extract",
    "extract_gray", "extract_many", "extract_one", "extractor", "frames", "frames_for", "image_list",
    "list_images",
    "read_bytes", "to_gray8", "work_scale",
]
