"""Session-wide test setup: a private demo cache, so tests never read or fill ~/.cache."""

import os
import tempfile

os.environ.setdefault("CREST_TRAIN_CACHE", tempfile.mkdtemp(prefix="crest_train_test_cache_"))
