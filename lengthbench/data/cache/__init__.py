"""The canonical feature cache (a package): Samples with the full standard history, prepared once per setting.

Layout (one folder per setting that matters, named by its hash; the settings are saved beside)::

    <cache root>/<dataset>/<split>/<settings hash>/
        settings.json                      what the hash covers (human-readable)
        part-000-of-001/manifest.json      a full prepare is part 0 of 1
        part-000-of-001/shard-00000.pt     torch.save of {key: stacked tensor} + lists of strings
        part-002-of-008/...                `--shard 2/8`: every 8th source starting at source 2

- The cache root is ``cache_dir``, else ``$LENGTHBENCH_CACHE``, else ``~/.cache/lengthbench``.
- The key hash covers the schema and feature versions, the feature config, the protocol, the
  dataset, the split, the windows and the sources' identity (sim: seed and count; real: the
  sorted relative file names). The history is never truncated here: one cache serves every
  observation length.
- A part is reused only when its manifest matches the settings and every shard file has the size
  and BLAKE2b digest the manifest recorded; a mismatched or unreadable manifest rebuilds the part,
  a corrupt or missing shard rebuilds that shard. Nothing is silently reused.
- No file is trusted, not even one whose digest matches (a manifest can be rewritten): a
  manifest is type-checked field by field and its shard names must be the cache's own
  (``shard-NNNNN.pt``, resolved inside the part folder: ``../x``, absolute paths, separators and
  links out are refused); a shard is loaded with ``weights_only=True`` and must hold exactly the
  keys, dtypes and shapes the settings imply (``[S, N, T_obs, 2]`` …), finite floats and codes in
  range. A garbage, pickled, too deeply nested or malformed file is a warning line and a rebuild
  of that part or shard (``load_split``, ``prepare_split``), or a one-line ``DataError`` naming
  the file (``CachedSplit`` opened directly) — never a traceback.
- Every file is written atomically (``lengthbench.core.io``: a temp file in the same folder,
  fsync, ``os.replace``).
- A source whose file is corrupt or incomplete (``DataError``) is skipped and listed in the
  manifest's ``bad_files``; each one is printed as a warning line, and a summary line counts
  good and bad sources.
- ``load_split`` merges the parts of one complete ``of-N`` set (preparing any missing part here)
  and serves Samples by indexing the stacked shard tensors, which are memory-mapped
  (``torch.load(weights_only=True, mmap=True)``): no pickled objects, no per-sample objects.

Modules: ``keys`` (settings, hash, paths, digests), ``shards`` (building shard files, the
process pool), ``manifest`` (part manifests, reuse checks, summaries), ``prepare``
(``prepare_split``), ``dataset`` (``CachedSplit``, ``load_split``, ``split_identity``).
"""

from lengthbench.data.cache.dataset import CachedSplit, load_split, sample_identities, split_identity
from lengthbench.data.cache.keys import CACHE_ENV, SCHEMA_VERSION, cache_root, parse_shard, split_cache_dir
from lengthbench.data.cache.manifest import PrepareSummary
from lengthbench.data.cache.prepare import SAMPLES_PER_SHARD, prepare_split

__all__ = [
    "SCHEMA_VERSION",
    "SAMPLES_PER_SHARD",
    "CACHE_ENV",
    "PrepareSummary",
    "CachedSplit",
    "cache_root",
    "parse_shard",
    "prepare_split",
    "load_split",
    "split_cache_dir",
    "split_identity",
    "sample_identities",
]
