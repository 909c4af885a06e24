"""DexStudio's browser assets, installed as the `dexstudio_frontend` package.

Nothing here is Python code to import: the folder is a package only so that a wheel carries
the pages (`dashboard/`), their scripts and styles (`static/`), the studio page (`studio/`) and
the npm assets the server hosts itself (`node_modules/@mediapipe/hands`,
`node_modules/swagger-ui-dist`), and so that `backend.core.config.frontend_dir()` finds them
in an editable checkout and in an installed wheel alike. Run `npm ci` in this folder before
building a wheel (`make wheel` does).
"""
