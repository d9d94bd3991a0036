# The one image of compose.yaml: the slipgrip package and its dependencies.
FROM python:3.11-slim
WORKDIR /app
COPY . /app
RUN pip install --no-cache-dir -e . \
    && python -c "import zenoh, can, can_remote, canopen, cv2, common.vision"
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app
STOPSIGNAL SIGINT
CMD ["slipgrip", "--help"]
