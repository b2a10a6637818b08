"""The API's routers, assembled by server/app.py: create_app."""
