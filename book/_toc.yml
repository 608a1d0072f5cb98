format: jb-book
root: intro
parts:
  - caption: The paper
    chapters:
      - file: deviations
      - file: method
      - file: environment
  - caption: Results
    chapters:
      - glob: _generated/0[1-8]_*
  - caption: Beyond the paper (ours)
    chapters:
      - file: _generated/09_highway
      - file: _generated/12_minatar
  - caption: Using the artefact
    chapters:
      - file: reproducing
