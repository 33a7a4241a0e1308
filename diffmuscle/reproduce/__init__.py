"""The paper re-run in silico (`diffmuscle reproduce`): identification, the
four controllers of Table II and their closed-loop trials.

- `config`: Table II, Table I-B's spreads and [`ReproduceConfig`][];
- `pipeline`: the run, as functions returning data ([`run_reproduce`][]);
- `output`: the text table, `results.json`, `results.csv` and the figures.

```python
result = run_reproduce(ReproduceConfig.quick_config(), progress=print)
print(format_table(result))
write_outputs(result, "runs/quick")
```
"""

from .config import CONTROLLERS as CONTROLLERS
from .config import PAPER_TABLE_II as PAPER_TABLE_II
from .config import TABLE_I_B_SPREADS as TABLE_I_B_SPREADS
from .config import ReproduceConfig as ReproduceConfig
from .output import CSV_COLUMNS as CSV_COLUMNS
from .output import FIGURE_NUMBERS as FIGURE_NUMBERS
from .output import format_table as format_table
from .output import make_figures as make_figures
from .output import results_csv as results_csv
from .output import results_json as results_json
from .output import write_outputs as write_outputs
from .pipeline import Identification as Identification
from .pipeline import Progress as Progress
from .pipeline import ReproduceResult as ReproduceResult
from .pipeline import Stages as Stages
from .pipeline import TrialGrid as TrialGrid
from .pipeline import build_controllers as build_controllers
from .pipeline import choose_excursions as choose_excursions
from .pipeline import identify as identify
from .pipeline import model_loads as model_loads
from .pipeline import perturb_truth as perturb_truth
from .pipeline import phi_nom_for_rest as phi_nom_for_rest
from .pipeline import run_closed_loops as run_closed_loops
from .pipeline import run_reproduce as run_reproduce
from .pipeline import summarise as summarise
from .pipeline import trial_grid as trial_grid
