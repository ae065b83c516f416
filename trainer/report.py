"""The report's former name: the module is `bitterwarp.trainer.study.report`."""

import sys

from bitterwarp.trainer.study import report as _report

sys.modules[__name__] = _report
