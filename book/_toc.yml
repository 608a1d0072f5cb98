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
      - file: _generated/10_adversarial_agents
      - file: _generated/11_solution_certificate
      - file: _generated/12_adaptive_eps
      - file: _generated/13_minatar
  - caption: Using the artefact
    chapters:
      - file: reproducing
