# The cell controller service image. Built from the same pinned constraints as `make test`.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app

# OpenCV (headless) and pybullet's renderer need these shared libraries at run time.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

COPY pyproject.toml constraints.txt README.md ./
COPY cell ./cell
COPY drivers ./drivers
COPY api ./api
COPY tasks ./tasks
# the console script `cell` is tools.cli:main
COPY tools ./tools
RUN pip install --no-cache-dir -c constraints.txt .

RUN useradd --create-home cell
USER cell
WORKDIR /home/cell
# Inside a container the API must listen beyond loopback; publish the port with care and
# set CELL_API_TOKEN (otherwise a token is generated and printed once at start).
ENV CELL_API_HOST=0.0.0.0
EXPOSE 8000
ENTRYPOINT ["cell"]
CMD ["serve"]
