"""The operator's station: lapclip's own web page for the person who decides at the gate.

``screen.py`` turns the gate's state and the question being asked into what the page shows (pure functions);
``station.py`` holds everything the web server's thread and the diagram's thread share, behind one lock (the
pages, who controls, the question, the click waiting to be answered, the last click's result);
``web_operator.py`` is the operator the gate asks (``WebOperator``); ``server.py`` the Starlette app and the
uvicorn server in its own thread; ``access.py`` who may reach it (the listen address, the token, the
embedded Meshcat's address); ``assets/`` the page's HTML, JavaScript and CSS (docs/architecture.md,
"The operator's station").
"""
