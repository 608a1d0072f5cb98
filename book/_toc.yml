format: jb-book
root: intro
parts:
  - caption: Results
    chapters:
      - glob: _generated/[0-9][0-9]_*
  - caption: Using the artefact
    chapters:
      - file: reproducing
