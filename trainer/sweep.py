"""The sweep's former name: the module is `bitterwarp.trainer.study.sweep`.

Kept for code that imports `bitterwarp.trainer.sweep` and for workers started by a driver of an
earlier version (`python -m bitterwarp.trainer.sweep worker ...`); both get the moved module.
"""

import runpy
import sys

if __name__ == "__main__":
  runpy.run_module("bitterwarp.trainer.study.sweep", run_name="__main__", alter_sys=True)
else:
  from bitterwarp.trainer.study import sweep as _sweep

  sys.modules[__name__] = _sweep
