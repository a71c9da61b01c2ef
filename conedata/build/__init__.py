"""`conedata build`: filter -> split -> augment -> export, streaming, on every core.

The release is a pure function of (store contents, config). Crops are processed in chunks of a
fixed size in name order; worker processes fetch, decode, transform, encode and write the images
of a chunk, and the main process consumes the chunks strictly in order, so the bytes do not
depend on the number of workers. Randomness (boundary crops) is seeded per crop from the salt and
the crop name. The build happens in `<out>.partial` and is swapped into place only when done.

One concern a module: `config` (the settings and their checks), `chunks` (a task and its
result), `worker` (what a worker process does with a chunk, and the pool), `pipeline` (the
build from listing to swap), `staging` (the stage, the lock and the swap), `summary`,
`manifest` and `datacard` (the files that describe a release).
"""

from conedata.build.chunks import CHUNK
from conedata.build.config import BuildConfig, BuildError
from conedata.build.pipeline import build
from conedata.build.staging import is_release, remove_tree
from conedata.build.summary import Summary

__all__ = ["CHUNK", "BuildConfig", "BuildError", "Summary", "build", "is_release", "remove_tree"]
