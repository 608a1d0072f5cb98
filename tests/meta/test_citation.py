"""The conventions of research software: a licence file that matches the package metadata, and a
``CITATION.cff`` that is valid Citation File Format 1.2.0, names this version and the paper."""

from __future__ import annotations

import json
import re
import tomllib

import jsonschema
import yaml
from repo import ROOT  # tests/repo.py

import carrl

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
CITATION = yaml.safe_load((ROOT / "CITATION.cff").read_text())
SCHEMA = json.loads((ROOT / "tests" / "data" / "cff-1.2.0-schema.json").read_text())


def test_licence_file_is_the_one_the_metadata_names() -> None:
    assert PYPROJECT["license"] == "MIT" == CITATION["license"]
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License\n") and "Copyright (c) 2026 the carrl authors" in text
    assert "THE SOFTWARE IS PROVIDED \"AS IS\"" in text


def test_citation_is_valid_cff_1_2_0() -> None:
    assert CITATION["cff-version"] == "1.2.0"
    jsonschema.Draft7Validator(SCHEMA).validate(CITATION)


def test_citation_version_is_the_package_s() -> None:
    assert CITATION["version"] == PYPROJECT["version"] == carrl.__version__


def test_citation_references_the_paper() -> None:
    (paper,) = CITATION["references"]
    assert paper["title"] == "Certified Adversarial Robustness for Deep Reinforcement Learning"
    assert [a["family-names"] for a in paper["authors"]] == ["Lütjens", "Everett", "How"]
    assert paper["volume"] == 100 and paper["publisher"]["name"] == "PMLR"
    assert re.search(r"CoRL 2019", paper["conference"]["name"])
    assert paper["url"].startswith("https://proceedings.mlr.press/v100/")


def test_the_schema_check_can_fail() -> None:
    """The schema refuses what CFF forbids (so the validity test above means something)."""
    broken = {**CITATION, "authors": [{"nickname": "nobody"}], "version": None}
    errors = list(jsonschema.Draft7Validator(SCHEMA).iter_errors(broken))
    assert errors


def test_intro_page_includes_the_file_itself() -> None:
    """The book shows CITATION.cff by inclusion, so the page cannot drift from the file."""
    intro = (ROOT / "book" / "intro.md").read_text()
    assert re.search(r"```\{literalinclude\} \.\./CITATION\.cff", intro)
