"""Every setting of vocabtree, each default written once, validated once at construction.

The command line, evaluation, database headers and the HTTP parameters are built from these
frozen dataclasses; code below the :class:`~vocabtree.Database` façade trusts them. A change is a
new object (``dataclasses.replace(config, top=5)``), which validates again. One module a domain
(:mod:`.features`, :mod:`.search`, :mod:`.loops`, :mod:`.serve`), every name importable from here;
the one range rule of each setting and the checks are in :mod:`.rules`.
"""

from __future__ import annotations

from ..errors import ParameterError  # noqa: F401 - what the checks raise
from .features import (  # noqa: F401
    CENTRES,
    FEATURE_KINDS,
    FEATURES,
    SEED_MAX,
    FeatureConfig,
    FeatureKind,
    TreeConfig,
)
from .loops import (  # noqa: F401
    LOOKAHEAD,
    LOOP_METHODS,
    LOOP_VERIFY,
    LOOP_VERIFY_BINARY,
    NEW_PLACE,
    SEQSLAM_SPEEDS,
    SEQUENCE_SPEEDS,
    SEQUENCE_WHOLE,
    FabMapConfig,
    LoopConfig,
    SequenceConfig,
)
from .rules import (  # noqa: F401 - the checks and builders, used across the house
    INT64_MAX,
    check,
    checked_fields,
    choice,
    choices_of,
    default,
    from_dict,
    kind_of_field,
    need,
    one_of,
    rule,
    rule_of,
    updated,
)
from .search import (  # noqa: F401
    AFFINE_TILT,
    AFFINE_VIEWS_MAX,
    CODE_LEVELS,
    IDF_SOURCES,
    KEYPOINT_FORMS,
    MERGE_CHUNKS,
    SCORES,
    WEIGHTINGS,
    WHOLE_MODES,
    AddConfig,
    EmbeddingConfig,
    IndexConfig,
    PairsConfig,
    QueryConfig,
    VerifyConfig,
)
from .serve import (  # noqa: F401
    DASK_LOCAL_PER_CORE,
    METADATA_DEPTH,
    PAGE_MAX,
    SHARD_OPEN_WAIT,
    SHARD_REOPEN_EVERY,
    SHARD_REOPEN_WAIT,
    WORKER_CONNECT_WAIT,
    ListConfig,
    ServeConfig,
)
