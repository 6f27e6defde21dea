# GPUs for the model servers, on top of compose.yaml: the SAM3 detector and SpaceOM served by vLLM for the
# reasoner's OpenAI-compatible backend. Model folders come from ${GOALVLM_MODELS_DIR:-./models} (read-only):
# models/sam3 (a transformers Sam3Model checkpoint) and models/spaceom (a Qwen2.5-VL-family checkpoint).
#
#   docker compose -f compose.yaml -f compose.gpu.yaml --profile drones up --scale agent=2
services:
  detector:
    environment:
      GOALVLM_DETECTOR__BACKEND: sam3
      GOALVLM_DETECTOR__CHECKPOINT: /models/sam3
      GOALVLM_DETECTOR__DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  vllm:
    image: vllm/vllm-openai:v0.8.5
    command: ["--model", "/models/spaceom", "--served-model-name", "SpaceOM", "--host", "0.0.0.0",
              "--port", "8000", "--max-model-len", "8192", "--limit-mm-per-prompt", "image=4"]
    environment:
      HF_HUB_OFFLINE: "1"  # the weights are the mounted folder: nothing is downloaded
    volumes:
      - ${GOALVLM_MODELS_DIR:-./models}:/models:ro
    ipc: host  # PyTorch's shared-memory tensors between vLLM's processes
    expose: ["8000"]
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=2)"]
      interval: 10s
      timeout: 5s
      retries: 60
      start_period: 300s
    restart: unless-stopped
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  reasoner:
    environment:
      GOALVLM_REASONER__BACKEND: openai
      GOALVLM_REASONER__OPENAI_BASE_URL: http://vllm:8000/v1
      GOALVLM_REASONER__OPENAI_MODEL: SpaceOM
    depends_on:
      vllm:
        condition: service_healthy
