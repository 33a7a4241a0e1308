"""Batched robustness studies, following the data: a JSON config
(`config`) -> a factor table generated chunk by chunk (`table`) -> vmapped,
sharded, checkpointed closed-loop chunks (`batch`, `devices`, `run`,
`checkpoint`, `lock`) -> results, summaries and figures streamed from the
chunk files (`summary`, `output`). The config schema is in
`diffmuscle.study.config`.

```python
config = read_config("examples/study_small.json")
result = run_study(config, build_table(config), "runs/small", write=True)
print(format_summary(result.summary["by_controller"]))
```
"""

from .batch import build_controllers as build_controllers
from .batch import controller_gain as controller_gain
from .batch import make_reference as make_reference
from .batch import truth_params as truth_params
from .checkpoint import CHUNK_FORMAT as CHUNK_FORMAT
from .checkpoint import STATE_FILE as STATE_FILE
from .checkpoint import chunk_name as chunk_name
from .config import ERROR_KEYS as ERROR_KEYS
from .config import LOAD_KEYS as LOAD_KEYS
from .config import MAX_DRAWS as MAX_DRAWS
from .config import MAX_TRIALS as MAX_TRIALS
from .config import ControllerSpec as ControllerSpec
from .config import Factor as Factor
from .config import ReferenceSpec as ReferenceSpec
from .config import StudyConfig as StudyConfig
from .config import error_column as error_column
from .config import parse_config as parse_config
from .config import read_config as read_config
from .devices import initialize_distributed as initialize_distributed
from .devices import use_cpu_devices as use_cpu_devices
from .lock import LOCK_FILE as LOCK_FILE
from .lock import StudyBusyError as StudyBusyError
from .lock import study_lock as study_lock
from .output import CSV_MAX_ROWS as CSV_MAX_ROWS
from .output import csv_cells as csv_cells
from .output import varied_columns as varied_columns
from .output import write_results as write_results
from .run import StudyResult as StudyResult
from .run import chunk_rows_for_memory as chunk_rows_for_memory
from .run import plan_chunks as plan_chunks
from .run import run_study as run_study
from .summary import format_summary as format_summary
from .summary import summarise as summarise
from .summary import summarise_blocks as summarise_blocks
from .table import Group as Group
from .table import Table as Table
from .table import build_table as build_table
