format: jb-book
root: intro
parts:
  - caption: The paper
    chapters:
      - file: method
      - file: environment
  - caption: Results
    chapters:
      - glob: _generated/[0-9][0-9]_*
  - caption: Using the artefact
    chapters:
      - file: reproducing
