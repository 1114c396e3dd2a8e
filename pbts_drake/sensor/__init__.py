"""The simulated BRL TacTip: pin layout, skin mechanics, camera rendering and image processing."""
