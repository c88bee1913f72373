"""The operator dashboard: plain HTML, CSS and JS files, served by topside.server."""
