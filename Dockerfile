# BFM Studio on a slim Python base with the CPU build of torch; the G1 assets are fetched at build time.
#   docker build -t bfm-studio .
#   docker run --rm -p 8000:8000 -p 8080:8080 -v "$PWD/checkpoints:/app/checkpoints" bfm-studio
# Then open http://localhost:8000/ (pages, API docs) and http://localhost:8080/ (the 3D studio).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    BFM_CACHE_DIR=/app/.cache

WORKDIR /app
# torch first, from the CPU index, pinned as in pyproject.toml (a plain `pip install torch` pulls CUDA).
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY bfm bfm
COPY studio studio
COPY studio_web studio_web
COPY motions motions
# Editable, so that the package finds motions/, studio_web/ and checkpoints/ beside it in /app.
RUN pip install -e . && bfm assets fetch

RUN mkdir -p checkpoints/bfm checkpoints/proxy runs
EXPOSE 8000 8080
CMD ["bfm-studio", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8080"]
