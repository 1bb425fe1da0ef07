"""The bus router: where the services (and outside Zenoh tools) meet, tcp/127.0.0.1:7447.

Inputs: none. Outputs: none; holds the `alive/router/<instance>` liveliness token.
"""
