# One image for every service, the Rerun viewer and the recorder.
#   docker compose -f deploy/compose.yaml up --build
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 RERUN_ANALYTICS=off
WORKDIR /app

# torch's CPU wheel (a plain `torch==2.13.0` from PyPI is the multi-GB CUDA build).
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY deploy ./deploy
COPY ofa ./ofa
RUN pip install .

# Services connect to the router named in the environment (compose sets tcp/router:7447).
CMD ["ofa", "--help"]
