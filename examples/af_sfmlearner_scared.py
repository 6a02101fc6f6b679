"""Train and evaluate AF-SfMLearner: on a SCARED folder when given one, else on the built-in synthetic lumen.

    python examples/af_sfmlearner_scared.py                       # synthetic default
    python examples/af_sfmlearner_scared.py --data-root SCARED    # published settings on a SCARED folder

The same data, budget and protocol as `mdass_scared.py` (see `scared_example.py`).
"""

from scared_example import main

if __name__ == "__main__":
    main("af_sfmlearner", default_steps=150)
