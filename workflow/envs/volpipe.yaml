# Software of every volpipe rule, for `snakemake --use-conda` (the default set-up is the project's
# virtual environment, `make demo`, which installs the same packages from pyproject.toml).
channels:
  - conda-forge
dependencies:
  - python>=3.11
  - pip
  - pip:
      - -e ../..
