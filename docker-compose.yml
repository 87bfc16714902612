# cardiopace as one container: `docker compose up -d --build`, then open http://localhost:8000.
#
# Secret key: none is set here. On first start the service generates one into the volume
# (/data/secret_key, mode 0600) and reuses it on every later start. To supply your own key
# instead, keep it in an env file outside version control (add the file to .gitignore):
#
#   python3 -c 'import secrets; print("CARDIOPACE_SECRET_KEY=" + secrets.token_urlsafe(48))' \
#     > cardiopace.env && chmod 600 cardiopace.env
#
# and give the service the line `env_file: cardiopace.env`. .dockerignore keeps *.env files
# out of the image.
#
# Scale-out (a later issue) will add a profile with postgres and redis services, and point
# CARDIOPACE_DATABASE_URL at postgres. They are not defined yet.

services:
  cardiopace:
    build:
      context: .
    image: cardiopace:latest
    ports:
      # Publish on 127.0.0.1:8000:8000 instead to reach the service from this host only.
      - "8000:8000"
    volumes:
      - cardiopace-data:/data
    environment:
      # Browser origins allowed on the API and the WebSocket; set a comma-separated list in
      # the shell (or in .env next to this file) when the service is reached under another name.
      CARDIOPACE_ALLOWED_ORIGINS: ${CARDIOPACE_ALLOWED_ORIGINS:-http://localhost:8000}
    restart: unless-stopped

volumes:
  cardiopace-data:
