"""Train and evaluate M-DASS: on a SCARED folder when given one, else on the built-in synthetic lumen.

    python examples/mdass_scared.py                       # synthetic default, a few minutes on a CPU
    python examples/mdass_scared.py --baselines           # also Monodepth2 and AF-SfMLearner, same budget
    python examples/mdass_scared.py --data-root SCARED    # published settings on a SCARED folder

Without `--data-root`, a small synthetic dataset in the SCARED AF layout is rendered once into a
cache folder and read back with the SCARED loader; the last three sequences are held out. The script prints
the Table 1 metrics of the untrained network and of the trained one on the held-out frames, and
saves pictures (input | prediction | ground truth) in the run folder.
"""

from scared_example import main

if __name__ == "__main__":
    main("mdass", default_steps=150)
