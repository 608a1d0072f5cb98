# Reproducible environment for the CARRL artefact. Default command: the test suite.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends make g++ git \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /carrl
COPY environment.lock pyproject.toml README.md ./
RUN python -m venv .venv && .venv/bin/pip install --upgrade pip \
    && .venv/bin/pip install -r environment.lock
COPY . .
RUN .venv/bin/pip install --no-deps --no-build-isolation -e . && touch .venv/.carrl-installed
CMD ["make", "test"]
