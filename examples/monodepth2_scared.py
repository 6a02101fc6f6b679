"""Train and evaluate Monodepth2: on a SCARED folder when given one, else on the built-in synthetic lumen.

    python examples/monodepth2_scared.py                       # synthetic default
    python examples/monodepth2_scared.py --data-root SCARED    # published settings on a SCARED folder

The same data, budget and protocol as `mdass_scared.py` (see `scared_example.py`).
"""

from scared_example import main

if __name__ == "__main__":
    main("monodepth2", default_steps=150)
