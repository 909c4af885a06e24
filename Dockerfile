# DexStudio image for docker-compose.yml (API, workers, Ray nodes).
# The product is installed as a wheel (not editable): pages, studio and npm assets are package
# data (the dexstudio_frontend package), so nothing reads the source tree at run time.
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 MUJOCO_GL=egl
# EGL with Mesa's software driver: the workers render run videos and the API demo videos
# offscreen without a GPU (the same packages as the Makefile's GL_PACKAGES; libgl1-mesa-dri
# is only a recommendation of libegl-mesa0, so --no-install-recommends needs it named).
RUN apt-get update && apt-get install -y --no-install-recommends nodejs npm \
    libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# The CPU build of the pinned torch (the default index would pull a CUDA build); its own
# dependencies come with the rest, at their pinned versions.
RUN pip install pip==26.3 \
    && pip install --no-deps torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
# npm assets first (MediaPipe Hands, Swagger UI): they change less often than the code.
COPY frontend/package.json frontend/package-lock.json frontend/
RUN cd frontend && npm ci --no-audit --no-fund
COPY pyproject.toml README.md constraints.txt ./
COPY backend backend
COPY workers workers
COPY frontend frontend
RUN pip install -c constraints.txt --build-constraint constraints.txt ".[ray]"
COPY assets /app/assets
# Run from a folder without the sources: the installed package is what runs.
WORKDIR /app
EXPOSE 8000
CMD ["dexstudio", "serve", "--host", "0.0.0.0"]
